"""The QDP low level as a policy: query + observation -> actions, with terminal checks.

Every control step the runtime estimates the queried states ``s_i``, ``s_j`` (the encoder on the
scene cloud and the end-effector state — or the simulator's true states for QDP-A), appends
``[s_i, s_j, s_e]`` to a short history, and when its action queue is empty asks the query's skill
decoder for a chunk, of which it queues the ``n_action_steps`` (8) actions that follow the last
observation. A new query clears the history and the queue. Terminal checks judge each skill from
the *estimated* states and the end-effector state (:class:`TerminalConfig`); a per-skill time-out
ends a skill that never finishes.

Several environments are served at once by :meth:`QdpPolicy.act_batch`: the encoder runs on all
clouds in one batch, and the decoders sample the chunks that are due, one batch per skill.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from qdp.assembly.furniture import FurnitureSpec, get_furniture
from qdp.assembly.predicates import SkillTolerances
from qdp.assembly.skills import SKILL_TIMEOUTS, Query, Skill
from qdp.policies.qdp.decoder import SkillDecoder
from qdp.policies.qdp.encoder import QueryCentricEncoder
from qdp.policies.qdp.states import (clip_gripper_width, condition_vector, ee_state, folded_heading, queried_targets,
                                    swing_axis)
from qdp.assembly.transforms import quat_to_mat
from qdp.models.diffusion import check_spacing
from qdp.perception import SyntheticCloud
from qdp.policies.qdp.refine import GeometricRefiner, RefineConfig
from qdp.policies.registry import load_model


@dataclass(frozen=True)
class TerminalConfig:
    """Thresholds of the terminal checks, on estimated states (m, rad).

    They follow where the scripted expert ends each skill in the demonstrations (one_leg, Medium):
    stabilize ends with the tabletop in the corner and the hand 0.20 m above it; grasp with the
    leg held (opening 0.032 m) and lifted ~0.15 m (the check waits for 0.13 m: stopping at a
    lower lift hands insert a state its decoder never saw, and it then missed the hole); insert with the leg 0.051 m above the hole, the
    gripper open and the hand 0.055 m above the leg's origin; screw with the leg seated (0.031–0.036
    m above the hole), the gripper open and the hand lifted off.
    Known limit of the screw check: once the leg is seated the encoder's estimate of its height can be
    several millimetres high and the decoder rarely lifts the hand off, so with the encoder the check
    often does not fire and the decoder turns the tightened leg until the time-out, which can drag
    the tabletop out of the fixture. A looser height (0.043 m) without the lift-off fired early on
    true states (QDP-A: partly screwed legs), so the thresholds stay where the expert ends.
    With refined estimates (``QdpPolicy(refine=...)``) "at the hole" means the estimated peg end
    within ``insert_xy_refined`` of the hole's axis: the thread catches within 2 mm, and a leg
    let go further off rests in the hole without catching. A leg that has caught can sit just
    outside that (the thread holds it where it caught), so the hold gives way after
    ``hold_steps_refined`` steps of the decoder asking to let go.
    """

    stabilize_pos: float = SkillTolerances.stabilize_pos  # the predicate's tolerance, defined once
    stabilize_yaw: float = SkillTolerances.stabilize_yaw
    stabilize_clearance: float = 0.18
    grasp_width: tuple[float, float] = (0.010, 0.070)
    grasp_lift: float = 0.13
    grasp_xy: float = 0.015
    open_width: float = 0.070
    insert_xy: float = 0.006
    insert_xy_refined: float = 0.002
    hold_steps_refined: int = 24
    insert_height: float = 0.056
    insert_clearance: float = 0.045
    screw_height: float = 0.037
    screw_clearance: float = 0.055
    hold_until_at_hole: bool = True
    """Insert never opens the gripper before the estimated leg is where the insert check wants it
    (``insert_xy`` / ``insert_height`` from the hole): the decoder, which cannot see whether
    the thread has caught, otherwise often let go of the leg above the tabletop or beside the
    hole, and a fallen leg is lost to the whole task. Held, the leg goes up with the hand when
    the decoder backs off, and the decoder tries again from there."""
    timeouts: dict = field(default_factory=lambda: dict(SKILL_TIMEOUTS))


class _Slot:
    """Per-environment state: the current query, the history of conditions, the action queue."""

    def __init__(self, n_obs: int):
        self.query: Query | None = None
        self.hist: deque = deque(maxlen=n_obs)
        self.queue: deque = deque()
        self.steps = 0
        self.held = 0  # steps insert has kept the gripper closed against the decoder
        self.rest_z: float | None = None
        self.last: dict | None = None
        # part id -> (R (3, 3), t (3,)) the refiner last fitted; ("contact", j) -> (3,); ("hand", part id) ->
        # (R, t) that part in the tool frame while the fingers hold it
        self.fits: dict = {}
        self.err = np.zeros(2)  # summed part / contact position errors (m), privileged diagnostics
        self.n_err = np.zeros(2)


class QdpPolicy:
    """QDP's low level (Policy protocol: ``reset``, ``act``, ``done``; plus ``act_batch``).

    Args:
        furniture: the task's furniture (spec or name).
        decoders: ``{skill: SkillDecoder}`` (all four for a whole task).
        encoder: the query-centric encoder, or None to condition on the true states (QDP-A).
        refine: a :class:`~qdp.policies.qdp.refine.RefineConfig` to fit the parts' meshes to the
            cloud from the encoder's estimates (:class:`~qdp.policies.qdp.refine.GeometricRefiner`),
            or None for the encoder's estimates as they are (the paper's low level).
        jit: sample with the decoders' U-Nets traced and frozen by TorchScript (faster at small
            batches on a CPU; the same outputs up to float rounding).
        cloud_source: makes the cloud the encoder sees from an observation (default: a
            ``SyntheticCloud`` of the encoder's point count).
        terminal: thresholds of the terminal checks.
        seed: seed of the diffusion sampling noise.
        n_envs: number of environments served by :meth:`act_batch`.
        inference_steps: DDIM steps (default: each decoder's); timestep_spacing: where they lie
            (default: each decoder's; ``trailing`` for few steps). action_steps: actions executed per
            chunk before re-planning (default: each decoder's ``n_action_steps``, 8).
        robot: whose gripper the default synthetic cloud draws and the refinement removes from
            the cloud (a registry name of :mod:`qdp.sim.robots`).
    """

    def __init__(self, furniture: FurnitureSpec | str, decoders: dict, encoder: QueryCentricEncoder | None = None,
                 cloud_source=None, terminal: TerminalConfig = TerminalConfig(), seed: int = 0, n_envs: int = 1,
                 device: str = "cpu", inference_steps: int | None = None, action_steps: int | None = None,
                 timestep_spacing: str | None = None, refine=None, jit: bool = False, robot: str = "panda"):
        self.spec = get_furniture(furniture) if isinstance(furniture, str) else furniture
        self.robot = robot
        self.decoders = {Skill.parse(k): v.eval().to(device) for k, v in decoders.items()}
        if jit:
            for d in self.decoders.values():
                d.use_jit(True)
        if not self.decoders:
            raise ValueError("QdpPolicy needs at least one skill decoder")
        rots = {d.cfg.rotation for d in self.decoders.values()}
        n_obs = {d.cfg.n_obs_steps for d in self.decoders.values()}
        if len(rots) != 1 or len(n_obs) != 1:
            raise ValueError(f"decoders disagree on rotation form {rots} or observation steps {n_obs}")
        self.rotation, self.n_obs = rots.pop(), n_obs.pop()
        self.encoder = encoder.eval().to(device) if encoder is not None else None
        if self.encoder is not None:
            if self.encoder.cfg.rotation != self.rotation:
                raise ValueError(f"encoder rotation form {self.encoder.cfg.rotation!r} != decoders' {self.rotation!r}")
            n = self.encoder.net
            if (n.n_parts, n.n_contacts) != (self.spec.n_parts, self.spec.n_contacts):
                raise ValueError(f"encoder was trained for {n.n_parts} parts / {n.n_contacts} contacts, "
                                 f"{self.spec.name} has {self.spec.n_parts} / {self.spec.n_contacts}")
            if cloud_source is None:
                cloud_source = SyntheticCloud(self.spec, n_points=self.encoder.cfg.n_points, table=self.encoder.cfg.table,
                                              seed=seed, robot=robot)
        self.cloud_source = cloud_source
        self.refiner = None
        if refine is not None:
            if self.encoder is None:
                raise ValueError("refine needs the encoder's estimates: QDP-A (true states) has nothing to refine")

            if not isinstance(refine, RefineConfig):
                raise TypeError(f"refine must be a RefineConfig or None, got {type(refine).__name__}")
            self.refiner = GeometricRefiner(self.spec, self.rotation, refine, robot=robot)
        self.terminal = terminal
        self.device = torch.device(device)
        if inference_steps is not None:
            most = min(d.cfg.train_steps for d in self.decoders.values())
            if not 1 <= inference_steps <= most:
                raise ValueError(f"inference_steps must be between 1 and {most} (the decoders' training steps), "
                                 f"got {inference_steps}")
        self.inference_steps = inference_steps
        if timestep_spacing is not None:
            check_spacing(timestep_spacing)
        self.timestep_spacing = timestep_spacing
        if action_steps is not None:
            most = min(d.cfg.horizon - d.cfg.n_obs_steps + 1 for d in self.decoders.values())
            if not 1 <= action_steps <= most:
                raise ValueError(f"action_steps must be between 1 and {most} (horizon - observation steps + 1), "
                                 f"got {action_steps}")
        self.action_steps = action_steps
        self.seed = seed
        self.n_envs = n_envs
        self.reset(seed)

    @property
    def uses_true_states(self) -> bool:
        return self.encoder is None

    @property
    def tracks_parts(self) -> bool:
        """The refiner tracks the parts' fitted poses from step to step (and across queries)."""
        return self.refiner is not None

    def reset(self, seed: int | None = None, keep_tracks: bool = False) -> None:
        """Forget every environment's query, history and queue. ``keep_tracks``: keep the
        refiner's fitted part poses (a new skill in the same episode; a new episode must not)."""
        if seed is not None:
            self.seed = seed
        self.gen = torch.Generator().manual_seed(int(self.seed))
        old = getattr(self, "slots", None)
        self.slots = [_Slot(self.n_obs) for _ in range(self.n_envs)]
        if keep_tracks and old is not None:
            for new, prev in zip(self.slots, old):
                new.fits = prev.fits

    def reset_env(self, env: int, seed: int | None = None) -> None:
        """Forget environment ``env``'s query, history and queue (a new episode there)."""
        self.slots[env] = _Slot(self.n_obs)
        if seed is not None and self.n_envs == 1:
            self.gen = torch.Generator().manual_seed(int(seed))

    # ----------------------------------------------------------------- states
    def _check_query(self, q: Query) -> None:
        s = Skill(q.skill)
        if s not in self.decoders:
            raise ValueError(f"no decoder for skill {s.name.lower()}; loaded: {[k.name.lower() for k in self.decoders]}")
        if not 0 <= q.part < self.spec.n_parts:
            raise ValueError(f"query part {q.part} does not exist in {self.spec.name} (0..{self.spec.n_parts - 1})")
        if not -1 <= q.contact < self.spec.n_contacts:
            raise ValueError(f"query contact {q.contact} does not exist in {self.spec.name} "
                             f"(0..{self.spec.n_contacts - 1}, or -1 for none)")

    def _check_obs(self, obs: dict) -> None:
        """The observation has what this policy reads: proprioception always; the true part poses
        (and contacts) only for QDP-A or a cloud composed from them (:class:`SyntheticCloud`). A
        rig observation (:mod:`qdp.perception.frames`) has no part poses, and needs none."""
        needs_parts = self.uses_true_states or isinstance(self.cloud_source, SyntheticCloud)
        try:
            r = obs["robot"]
            ok = np.shape(r["ee_pos"]) == (3,) and np.shape(r["ee_quat"]) == (4,) and np.size(r["gripper_width"]) == 1
            if needs_parts:
                ok = ok and np.shape(obs["parts"]) == (self.spec.n_parts, 7)
            if self.uses_true_states:
                ok = ok and np.shape(obs["contacts"]) == (self.spec.n_contacts, 7)
        except (KeyError, TypeError) as e:
            raise ValueError(f"observation lacks {e}: expected an AssemblyEnv observation"
                             + ("" if needs_parts else " or a rig observation (robot, time, frames)")) from None
        if not ok:
            raise ValueError(f"observation of the wrong shape for {self.spec.name}: parts {np.shape(obs.get('parts'))}, "
                             f"expected ({self.spec.n_parts}, 7); ee_pos (3,), ee_quat (4,), gripper_width (1,)")

    def estimate(self, obs_list: list[dict], queries: list[Query], envs: list[int] | None = None) -> list[dict]:
        """Queried states per environment: ``part_pos (3,)``, ``part_rot (rot_dim,)``,
        ``contact_pos (3,)`` and ``ee (10,)`` (numpy). ``envs``: the environments the observations
        come from (default none: no refinement is tracked from earlier steps)."""
        ee = np.stack([ee_state(o["robot"]["ee_pos"], o["robot"]["ee_quat"], np.asarray(o["robot"]["gripper_width"]).reshape(1))
                       for o in obs_list])
        qa = np.stack([q.as_array() for q in queries])
        if self.uses_true_states:
            tg = queried_targets(self.spec, qa, np.stack([o["parts"] for o in obs_list]),
                                 np.stack([o["contacts"] for o in obs_list]), self.rotation)
            est = {k: tg[k] for k in ("part_pos", "part_rot", "contact_pos")}
            est["contact_pos"] = np.where((qa[:, 2] >= 0)[:, None], est["contact_pos"], 0.0)
        else:
            pts = torch.from_numpy(np.stack([np.asarray(self.cloud_source.cloud(clip_gripper_width(o)).points, dtype=np.float32)
                                             for o in obs_list])).to(self.device)
            self._last_points = pts
            out = self.encoder.estimate(pts, torch.as_tensor(ee, dtype=torch.float32, device=self.device),
                                        torch.as_tensor(qa, device=self.device))
            if self.refiner is not None:
                r = [o["robot"] for o in obs_list]
                out, info = self.refiner.refine(pts, torch.as_tensor(np.stack([x["ee_pos"] for x in r])),
                                                torch.as_tensor(np.stack([x["ee_quat"] for x in r])),
                                                torch.as_tensor(ee[:, 9]), torch.as_tensor(qa), out,
                                                prior=self._priors(envs, qa))
                self._keep_fits(envs, qa, info)
            est = {k: v.cpu().numpy().astype(np.float64) for k, v in out.items()}
            est["contact_pos"] = np.where((qa[:, 2] >= 0)[:, None], est["contact_pos"], 0.0)
        return [{"part_pos": est["part_pos"][b], "part_rot": est["part_rot"][b], "contact_pos": est["contact_pos"][b],
                 "ee": ee[b]} for b in range(len(obs_list))]

    # ---------------------------------------------------------------- acting
    def _begin(self, slot: _Slot, q: Query) -> None:
        if slot.query != q:
            self._check_query(q)
            slot.query = q
            slot.hist.clear()
            slot.queue.clear()
            slot.steps = 0
            slot.held = 0
            slot.rest_z = None

    def act_batch(self, obs_list: list[dict], queries: list[Query], envs: list[int] | None = None) -> np.ndarray:
        """Actions ``(B, 10)`` for the environments ``envs`` (default ``0..B-1``)."""
        envs = list(range(len(obs_list))) if envs is None else list(envs)
        if len(envs) != len(obs_list) or len(queries) != len(obs_list):
            raise ValueError("act_batch: obs_list, queries and envs must have the same length")
        for o in obs_list:
            self._check_obs(o)
        for e, q in zip(envs, queries):
            self._begin(self.slots[e], q)
        ests = self.estimate(obs_list, queries, envs)
        due: dict[Skill, list[int]] = {}
        for b, (e, est) in enumerate(zip(envs, ests)):
            s = self.slots[e]
            if s.rest_z is None:
                s.rest_z = float(est["part_pos"][2])
            s.last = est
            s.hist.append(condition_vector(est["part_pos"], est["part_rot"], est["contact_pos"], est["ee"]))
            while len(s.hist) < self.n_obs:
                s.hist.appendleft(s.hist[0])
            if not s.queue:
                due.setdefault(Skill(s.query.skill), []).append(b)
        for skill, bs in due.items():
            dec = self.decoders[skill]
            cond = torch.as_tensor(np.stack([np.stack(self.slots[envs[b]].hist) for b in bs]), dtype=torch.float32,
                                   device=self.device)
            chunk = dec.sample(cond, generator=self.gen, steps=self.inference_steps,
                               spacing=self.timestep_spacing).cpu().numpy()
            start = self.n_obs - 1
            for b, c in zip(bs, chunk):
                self.slots[envs[b]].queue.extend(c[start:start + (self.action_steps or dec.cfg.n_action_steps)])
        out = np.empty((len(envs), 10), dtype=np.float64)
        for b, e in enumerate(envs):
            s = self.slots[e]
            out[b] = s.queue.popleft()
            s.steps += 1
            if (self.terminal.hold_until_at_hole and Skill(s.query.skill) == Skill.INSERT and out[b, 9] <= 0
                    and not self._at_hole(s.last)):
                s.held += 1
                if self.refiner is None or s.held <= self.terminal.hold_steps_refined:
                    out[b, 9] = 1.0  # keep holding the leg
        return out

    def _priors(self, envs, qa: np.ndarray) -> dict | None:
        """The refiner's last fits of each query's part and contact base in ``envs``, as its
        ``prior`` (None when nothing was fitted yet). Fits are kept per part and across queries:
        the leg tracked through insert starts the screw, where the encoder can be far off."""
        if envs is None:
            return None
        out = {k: [] for k in ("part_R", "part_t", "part_ok", "base_R", "base_t", "base_ok", "contact_pos", "contact_ok",
                               "part_hand_R", "part_hand_t", "part_hand_ok")}
        any_fit = False
        for e, q in zip(envs, qa):
            fits = self.slots[e].fits
            for kind, key in (("part", int(q[1])), ("base", self._base_of(int(q[2]))), ("part_hand", ("hand", int(q[1])))):
                f = fits.get(key) if key is not None else None
                any_fit |= f is not None
                out[kind + "_R"].append(f[0] if f is not None else torch.eye(3))
                out[kind + "_t"].append(f[1] if f is not None else torch.zeros(3))
                out[kind + "_ok"].append(f is not None)
            h = fits.get(("contact", int(q[2])))
            out["contact_pos"].append(h if h is not None else torch.zeros(3))
            out["contact_ok"].append(h is not None)
        if not any_fit:
            return None
        return {k: torch.tensor(v) if k.endswith("_ok") else torch.stack(v) for k, v in out.items()}

    def _base_of(self, contact: int) -> int | None:
        return None if contact < 0 else self.spec.part_id(self.spec.contacts[contact].part)

    def _keep_fits(self, envs, qa: np.ndarray, info: dict) -> None:
        if envs is None:
            return
        for b, (e, q) in enumerate(zip(envs, qa)):
            fits = self.slots[e].fits
            if info["part_ok"][b] or ("part_in_hand" in info and info["part_in_hand"][b]):
                fits[int(q[1])] = (info["part_R"][b].clone(), info["part_t"][b].clone())
            if "part_hand_ok" in info:  # the part in the tool frame while the fingers hold it
                if info["part_hand_ok"][b]:
                    fits[("hand", int(q[1]))] = (info["part_hand_R"][b].clone(), info["part_hand_t"][b].clone())
                else:
                    fits.pop(("hand", int(q[1])), None)
            base = self._base_of(int(q[2]))
            if base is not None and info["base_ok"][b]:
                fits[base] = (info["base_R"][b].clone(), info["base_t"][b].clone())
                fits[("contact", int(q[2]))] = info["contact_pos"][b].clone()

    def _at_hole(self, est: dict) -> bool:
        """The estimated leg is over the hole and low enough to have caught its thread.

        With refined (millimetre) estimates the check asks what the thread needs: the estimated
        peg end within ``insert_xy_refined`` of the hole's axis; otherwise the leg's origin within
        ``insert_xy`` (the encoder alone is several millimetres off)."""
        d = est["part_pos"] - est["contact_pos"]
        if self.refiner is not None:
            end = est["part_pos"] - self.spec.peg_end_offset * self._leg_axis(est["part_rot"])
            e = end - est["contact_pos"]
            return bool(np.hypot(e[0], e[1]) <= self.terminal.insert_xy_refined and d[2] <= self.terminal.insert_height)
        return bool(np.hypot(d[0], d[1]) <= self.terminal.insert_xy and d[2] <= self.terminal.insert_height)

    def _leg_axis(self, rot: np.ndarray) -> np.ndarray:
        """The leg's long (*y*) axis in the world from its rotation features."""
        if self.rotation == "quat":
            return quat_to_mat(rot)[:, 1]
        return swing_axis(rot)

    def record_truth(self, obs_list: list[dict], queries: list[Query], envs: list[int] | None = None) -> None:
        """Score the estimates just made for ``envs`` against the simulator's true states in
        ``obs_list`` (environment observations), for :meth:`skill_diagnostics`: privileged, used
        only to attribute failures in the records, never read by ``act`` or ``done``. The episode
        runner calls it after every ``act_batch``; observations without the truth are skipped."""
        if self.uses_true_states or any("contacts" not in o or "parts" not in o for o in obs_list):
            return
        envs = list(range(len(obs_list))) if envs is None else list(envs)
        qa = np.stack([q.as_array() for q in queries])
        tg = queried_targets(self.spec, qa, np.stack([o["parts"] for o in obs_list]),
                             np.stack([o["contacts"] for o in obs_list]), self.rotation)
        ests = [self.slots[e].last for e in envs]
        for b, e in enumerate(envs):
            s = self.slots[e]
            s.err[0] += np.linalg.norm(ests[b]["part_pos"] - tg["part_pos"][b])
            s.n_err[0] += 1
            if qa[b, 2] >= 0:
                s.err[1] += np.linalg.norm(ests[b]["contact_pos"] - tg["contact_pos"][b])
                s.n_err[1] += 1

    def skill_diagnostics(self, env: int = 0) -> dict | None:
        """Mean part / contact position estimation errors (mm) over the current skill so far."""
        s = self.slots[env]
        if self.uses_true_states or s.n_err[0] == 0:
            return None
        return {"part_pos": float(s.err[0] / s.n_err[0] * 1000),
                "contact_pos": float(s.err[1] / s.n_err[1] * 1000) if s.n_err[1] else None}

    def act(self, obs: dict, query: Query) -> np.ndarray:
        return self.act_batch([obs], [query], [0])[0]

    def last_estimate(self, env: int = 0) -> dict | None:
        """The states estimated at environment ``env``'s latest step (``part_pos``, ``part_rot``,
        ``contact_pos``, ``ee``; numpy), None before its first step: for logs and safety checks."""
        return self.slots[env].last

    def last_cloud(self, env: int = 0) -> np.ndarray | None:
        """``(N, 3)`` the encoder's cloud of the latest :meth:`estimate` batch's entry ``env``
        (world m), None for QDP-A or before a step."""
        pts = getattr(self, "_last_points", None)
        if pts is None or env >= len(pts):
            return None
        return pts[env].detach().cpu().numpy()

    # -------------------------------------------------------------- terminal
    def done(self, obs: dict, query: Query, env: int = 0) -> bool:
        """Terminal check of ``query`` for environment ``env`` from the latest estimates."""
        s = self.slots[env]
        if s.query != query or s.last is None:
            return False
        t = self.terminal
        if s.steps >= t.timeouts.get(Skill(query.skill), 10**9):
            return True
        est = s.last
        ee = est["ee"]
        width = float(ee[9])
        P, C = est["part_pos"], est["contact_pos"]
        sk = Skill(query.skill)
        if sk == Skill.STABILIZE:
            tq = np.asarray(obs["stabilize_target"], dtype=np.float64)  # (7,) position, wxyz quaternion
            tgt = np.eye(4)
            tgt[:3, :3], tgt[:3, 3] = quat_to_mat(tq[3:7]), tq[:3]
            if np.hypot(*(P[:2] - tgt[:2, 3])) > t.stabilize_pos:
                return False
            if self.rotation == "rotinv":
                want = folded_heading(tgt[:3, :3], self.spec.parts[query.part].symmetry)
                sym = self.spec.parts[query.part].symmetry
                d = np.arctan2(want[1] * est["part_rot"][0] - want[0] * est["part_rot"][1],
                               want[0] * est["part_rot"][0] + want[1] * est["part_rot"][1]) / sym
            else:
                R = quat_to_mat(est["part_rot"])
                sym = 2 * np.pi / self.spec.parts[query.part].symmetry
                d = (np.arctan2(R[1, 0], R[0, 0]) - np.arctan2(tgt[1, 0], tgt[0, 0]) + sym / 2) % sym - sym / 2
            return bool(abs(d) <= t.stabilize_yaw and ee[2] - P[2] >= t.stabilize_clearance)
        if sk == Skill.GRASP:
            lifted = P[2] - (s.rest_z if s.rest_z is not None else P[2]) >= t.grasp_lift
            held = t.grasp_width[0] <= width <= t.grasp_width[1]
            return bool(held and lifted and np.hypot(*(ee[:2] - P[:2])) <= t.grasp_xy)
        if sk == Skill.INSERT:
            return bool(self._at_hole(est) and width >= t.open_width and ee[2] - P[2] >= t.insert_clearance)
        d = P - C
        return bool(d[2] <= t.screw_height and width >= t.open_width and ee[2] - P[2] >= t.screw_clearance)



def load_qdp(furniture: FurnitureSpec | str, decoder_dirs: dict, encoder_dir: str | Path | None = None, **kw) -> QdpPolicy:
    """Build a :class:`QdpPolicy` from exported model folders (``{skill: path}``, encoder path or None)."""
    decs = {Skill.parse(k): load_model(p, SkillDecoder.kind) for k, p in decoder_dirs.items()}
    enc = load_model(encoder_dir, QueryCentricEncoder.kind) if encoder_dir is not None else None
    return QdpPolicy(furniture, decs, enc, **kw)
