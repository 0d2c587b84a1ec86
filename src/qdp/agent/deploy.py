"""The hierarchy on an arm and a rig: the deployment loop of ``qdp deploy``.

:class:`Deployment` runs the paper's hierarchy (:mod:`qdp.agent.hierarchy`) on the two contracts
of :mod:`qdp.robot.base` instead of an environment: every control step (10 Hz) it reads the arm's
state and the rig's latest frames, makes the *rig observation* (:mod:`qdp.perception.frames`:
proprioception, time-stamped calibrated frames, the fixture's calibrated pose — nothing else),
asks the low level for its terminal check and its action, passes the action through the safety
filter (:mod:`qdp.robot.safety`) and streams it to the arm. Between skills the empty hand moves
up out of the planner camera's view and the planner names the next query from the camera's image
and its facts (estimated from the rig's cloud by the low level's encoder,
:class:`~qdp.policies.qdp.scene.EstimatedScene`). It is the same sequence of calls as
``qdp eval-hierarchy --cloud rendered`` makes through the episode runner, so a simulated
deployment (``--arm sim --rig sim``) measures the same thing as that evaluation; what differs:

* nothing judges skills inside the loop: the evaluation ends an episode after ``max_failures``
  failed skills *by the simulator's predicates*; a deployment has none and runs until the planner
  says done, or to the decision, step or time limit;
* every command passes the safety filter (its default limits lie above what the trained skills
  command, so in simulation it changes nothing unless a policy misbehaves);
* a stop (a stale frame, a camera that stopped, an arm fault, a non-finite command or estimate,
  an exception of the policy or the planner, Ctrl-C) stops the arm where it is, gripper as it is.

With ``dry_run`` everything runs — frames, cloud, estimates, planner, the safety filter, the log
— but no command reaches the arm (it holds where it is; ``wait`` still paces the loop).

``judge`` (simulation only) is called after each skill and at the end to write the simulator's
verdict into the record; the loop never reads what it returns.
"""

from __future__ import annotations

import json
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from qdp.agent.hierarchy import build_low_level, legs_assembled, planner_scene
from qdp.assembly.predicates import scene_state_from_obs, skill_succeeded, task_success
from qdp.assembly.skills import SKILL_TIMEOUTS, Query, Skill
from qdp.common.errors import SafeStop
from qdp.common.files import write_json_atomic
from qdp.common.procs import worker_pool
from qdp.perception.frames import check_frames
from qdp.planner.benchmark import query_name
from qdp.planner.loop import PlannerAnswerError, PlannerConfig, VlmPlanner
from qdp.planner.openai_client import OpenAIClient
from qdp.planner.rules import RuleBasedPlanner
from qdp.robot.calibration_file import RigCalibration
from qdp.robot.log import DeployLog, is_deploy_log, read_log
from qdp.robot.base import ToolCommand
from qdp.robot.safety import SafetyConfig, SafetyFilter, SafetyStop, check_estimate
from qdp.robot.sim import SimArm, SimRig
from qdp.sim.env import AssemblyEnv

DEPLOY_OUTCOMES = ("planner_done", "invalid_answer", "decision_limit", "step_limit", "time_limit", "safe_stop",
                   "error", "interrupted")
"""How a run ends: the planner said done; it gave no acceptable answer; a limit; a safety stop
(:class:`~qdp.common.errors.SafeStop`); an exception of the policy or the planner (``error``);
Ctrl-C (``interrupted``)."""


@dataclass
class DeployConfig:
    """Behaviour of a deployment (the limits are in :class:`~qdp.robot.safety.SafetyConfig`).

    Attributes:
        max_steps: control steps per run.
        skill_timeouts: control steps per skill (default :data:`qdp.assembly.skills.SKILL_TIMEOUTS`).
        clear_view: move the empty hand up before the planner looks (after every skill but grasp).
        track_every: during grasp and insert give the planner's mask tracker a frame every this
            many steps (0: never).
        dry_run: compute and log every command, send none.
        planner_camera: the rig camera whose colour image the planner reads.
    """

    max_steps: int = 5000
    skill_timeouts: dict | None = None
    clear_view: bool = True
    track_every: int = 10
    dry_run: bool = False
    planner_camera: str = "front"

    def __post_init__(self):
        if self.max_steps < 1 or self.track_every < 0:
            raise ValueError(f"max_steps must be >= 1 and track_every >= 0, got {self.max_steps}, {self.track_every}")


@dataclass
class DeployRecord:
    """One run: its outcome, the executed queries, and what the safety layer did."""

    seed: int
    outcome: str = "planner_done"
    steps: int = 0
    """Control steps of the skills (the budget ``max_steps`` counts these)."""
    clear_view_steps: int = 0
    queries: list = field(default_factory=list)
    stop_reason: str | None = None
    planner_errors: list = field(default_factory=list)
    safety: dict = field(default_factory=dict)
    step_wall_s: dict = field(default_factory=dict)
    loop_time_s: float = 0.0
    wall_time_s: float = 0.0
    judge: dict | None = None
    """The simulator's verdict (simulation only; nothing in the loop reads it)."""

    def as_dict(self) -> dict:
        return asdict(self)


class _Stop(Exception):
    """Internal: ends the run with an outcome."""

    def __init__(self, outcome: str, reason: str | None = None):
        super().__init__(reason or outcome)
        self.outcome, self.reason = outcome, reason


class Deployment:
    """The hierarchy on an arm and a rig (module docstring).

    Args:
        arm: an :class:`~qdp.robot.base.Arm`; rig: a :class:`~qdp.robot.base.Rig` (same clock).
        planner: a :class:`~qdp.planner.loop.VlmPlanner` (any backend).
        low_level: a policy with ``reset``, ``act`` / ``act_batch``, ``done`` on rig observations.
        stabilize_target: ``(7,)`` the fixture's calibrated tabletop pose (position, wxyz).
        safety: :class:`~qdp.robot.safety.SafetyConfig`; config: :class:`DeployConfig`.
        log: a :class:`~qdp.robot.log.DeployLog` or None.
        judge: simulation only: ``judge(query or None) -> dict`` (module docstring).
    """

    def __init__(self, arm, rig, planner, low_level, stabilize_target, safety: SafetyConfig | None = None,
                 config: DeployConfig | None = None, log=None, judge: Callable | None = None):
        self.arm, self.rig, self.planner, self.low = arm, rig, planner, low_level
        self.stabilize_target = np.asarray(stabilize_target, dtype=np.float64).copy()
        if self.stabilize_target.shape != (7,) or not np.all(np.isfinite(self.stabilize_target)):
            raise ValueError("stabilize_target must be the fixture's (7,) pose [x, y, z, qw, qx, qy, qz]; "
                             "put it in the calibration file (fixture.stabilize_target)")
        self.safety_cfg = safety or SafetyConfig()
        self.cfg = config or DeployConfig()
        self.log, self.judge = log, judge
        self.timeouts = {**SKILL_TIMEOUTS, **(self.cfg.skill_timeouts or {})}
        self.spec = planner.spec

    # ------------------------------------------------------------ observation
    def observe(self) -> dict:
        """The rig observation now (raises :class:`~qdp.common.errors.SafeStop` on bad input)."""
        st = self.arm.state().check()
        fs = self.rig.read()
        now = float(self.rig.clock())
        check_frames(fs, now, self.rig.cameras, self.safety_cfg.max_frame_age_s)
        return {"robot": st.robot_obs(), "time": now, "frames": fs, "stabilize_target": self.stabilize_target.copy()}

    # ------------------------------------------------------------ low level
    def _done(self, obs: dict, q: Query) -> bool:
        low = self.low
        return bool(low.done(obs, q, env=0) if hasattr(low, "act_batch") else low.done(obs, q))

    def _act(self, obs: dict, q: Query) -> np.ndarray:
        low = self.low
        if hasattr(low, "act_batch"):
            return np.asarray(low.act_batch([obs], [q], [0])[0], dtype=np.float64)
        return np.asarray(low.act(obs, q), dtype=np.float64)

    def _estimate(self) -> dict | None:
        f = getattr(self.low, "last_estimate", None)
        return f(0) if f is not None else None

    # ------------------------------------------------------------ commands
    def _send(self, cmd: ToolCommand, state) -> ToolCommand:
        safe = self.filter.filter(cmd, state)
        if not self.cfg.dry_run:
            self.arm.command(safe)
        self.arm.wait()
        return safe

    def _clear_view(self, steps: int = 15) -> None:
        """The same motion as :func:`qdp.evaluation.perturbations.clear_view`: open in place
        (5 steps), then straight up to 0.30 m keeping the orientation."""
        st = self.arm.state().check()
        p0, R = np.array(st.tool_pos), ToolCommand.hold(st, -1.0).rot
        for _ in range(5):
            self._send(ToolCommand(p0, R, -1.0), self.arm.state().check())
        goal = np.array([p0[0], p0[1], max(p0[2], 0.30)])
        for k in range(1, steps + 1):
            self._send(ToolCommand(p0 + (goal - p0) * k / steps, R, -1.0), self.arm.state().check())
        self.n_clear += 5 + steps

    def _clock_check(self) -> None:
        if float(self.rig.clock()) - self.t_start > self.safety_cfg.max_time_s:
            raise _Stop("time_limit", f"the run reached its time limit of {self.safety_cfg.max_time_s} s")

    # ------------------------------------------------------------ the run
    def run(self, seed: int = 0) -> DeployRecord:
        """One run of the hierarchy from the scene as it is. Never raises for what happens in
        the loop: the record says how it ended, and the arm is stopped on anything but a normal end."""
        self.filter = SafetyFilter(self.safety_cfg, float(self.arm.period_s))
        rec = DeployRecord(seed=int(seed))
        self.rec, self.n_steps, self.n_clear, self.walls = rec, 0, 0, []
        self.t_start, t0 = float(self.rig.clock()), time.perf_counter()
        self._event("start", sync=True, seed=seed, dry_run=self.cfg.dry_run)
        try:
            self._loop(seed)
        except _Stop as s:
            rec.outcome, rec.stop_reason = s.outcome, s.reason
            if s.outcome in ("safe_stop", "error"):
                self._stop_arm(s.reason)
        except SafeStop as e:
            rec.outcome, rec.stop_reason = "safe_stop", f"{type(e).__name__}: {e}"
            self._stop_arm(rec.stop_reason)
        except KeyboardInterrupt:
            rec.outcome, rec.stop_reason = "interrupted", "Ctrl-C"
            self._stop_arm("interrupted (Ctrl-C)")
        except Exception as e:  # a policy or planner exception: stop, record, do not act further
            rec.outcome, rec.stop_reason = "error", f"{type(e).__name__}: {e}"
            self._stop_arm(rec.stop_reason, tb=traceback.format_exc())
        rec.steps, rec.clear_view_steps = self.n_steps, self.n_clear
        rec.safety = self.filter.counters.as_dict()
        w = np.array(self.walls, dtype=float)
        budget = self.safety_cfg.step_budget_s
        rec.step_wall_s = ({"median": round(float(np.median(w)), 4), "p95": round(float(np.percentile(w, 95)), 4),
                            "max": round(float(w.max()), 4), "over_budget": int((w > budget).sum()),
                            "budget": budget} if len(w) else {})
        rec.loop_time_s = round(float(self.rig.clock()) - self.t_start, 3)
        rec.wall_time_s = round(time.perf_counter() - t0, 2)
        if self.judge is not None:
            rec.judge = self.judge(None)
        if self.log is not None:
            self.log.close({"outcome": rec.outcome, "stop_reason": rec.stop_reason, "steps": rec.steps,
                            "queries": [q["name"] for q in rec.queries], "safety": rec.safety,
                            "step_wall_s": rec.step_wall_s, "judge": rec.judge})
        return rec

    def _event(self, kind: str, sync: bool = False, **kw) -> None:
        if self.log is not None:
            self.log.event(kind, sync=sync, **kw)

    def _stop_arm(self, reason: str, tb: str | None = None) -> None:
        try:
            self.arm.stop()
            stopped = True
        except Exception as e:  # the arm itself failed: say so, nothing more can be done here
            stopped, reason = False, f"{reason}; arm.stop() failed: {e}"
        self.rec.stop_reason = reason
        self._event("stop", sync=True, reason=reason, arm_stopped=stopped, traceback=tb)

    def _planner_frame(self, rgb: bool = True):
        return self.rig.planner_frame(self.cfg.planner_camera) if rgb else \
            self.rig.planner_frame(self.cfg.planner_camera, rgb=False)

    def _reset_planner(self, obs: dict) -> None:
        try:
            self.planner.reset(self._planner_frame(), obs)
        except PlannerAnswerError as e:
            self.rec.planner_errors = list(e.errors)
            raise _Stop("invalid_answer", "; ".join(map(str, e.errors))[:500]) from None
        self._log_plan_step("identify", obs)

    def _log_plan_step(self, kind: str, obs: dict, q: Query | None = None) -> None:
        steps = getattr(self.planner, "steps", None)
        if self.log is None or not steps:
            return
        step = steps[-1]
        k = len(steps) - 1
        if getattr(step, "image", None):
            self.log.png(f"plan_{k:02d}", step.image)
        self._event("decision", sync=True, index=k, phase=kind, t=obs["time"],
                    query=None if q is None else query_name(self.spec, q), answer=step.parsed or {},
                    facts=step.facts, rejected=list(step.rejected), errors=list(step.errors))

    def _decide(self, obs: dict) -> Query | None:
        try:
            q = self.planner.next_query(self._planner_frame(), obs)
        except PlannerAnswerError as e:
            self.rec.planner_errors = list(e.errors)
            raise _Stop("invalid_answer", "; ".join(map(str, e.errors))[:500]) from None
        self._log_plan_step("next_query", obs, q)
        return q

    def _loop(self, seed: int) -> None:
        cfg, low = self.cfg, self.low
        obs = self.observe()
        self._reset_planner(obs)
        k = 0
        while True:
            if k >= self.safety_cfg.max_decisions:
                raise _Stop("decision_limit", f"{k} planner decisions (limit {self.safety_cfg.max_decisions})")
            self._clock_check()
            q = self._decide(obs)
            if q is None:
                raise _Stop("planner_done")
            if self.n_steps >= cfg.max_steps:
                raise _Stop("step_limit", f"{self.n_steps} control steps (limit {cfg.max_steps})")
            if k > 0 and getattr(low, "tracks_parts", False):
                low.reset(seed=seed * 1000 + k, keep_tracks=True)
            else:
                low.reset(seed=seed * 1000 + k)
            obs = self._skill(q, k, obs)
            k += 1

    def _skill(self, q: Query, k: int, obs: dict) -> dict:
        cfg = self.cfg
        budget = min(self.timeouts[Skill(q.skill)], cfg.max_steps - self.n_steps)
        track = cfg.track_every if q.skill in (Skill.GRASP, Skill.INSERT) else 0
        name = query_name(self.spec, q)
        steps, done = 0, False
        while True:
            t0 = time.perf_counter()
            if steps > 0:
                obs = self.observe()
            t_obs = time.perf_counter()
            done = self._done(obs, q)
            if done or steps >= budget:
                break
            a = self._act(obs, q)
            est = self._estimate()
            check_estimate(est)
            t_pol = time.perf_counter()
            state = self.arm.state().check()
            cmd = ToolCommand.from_action(a) if np.all(np.isfinite(a)) else None
            if cmd is None:
                raise SafetyStop(f"the policy's action is not finite ({a.tolist()}); stopping the arm")
            safe = self._send(cmd, state)
            steps += 1
            self.n_steps += 1
            t_end = time.perf_counter()
            wall = t_end - t0
            self.walls.append(wall)
            if wall > self.safety_cfg.step_budget_s:
                self.filter.counters.overruns += 1
            if self.log is not None:
                cloud = getattr(self.low, "last_cloud", lambda e=0: None)(0)
                fname = self.log.frames(self.n_steps, obs["frames"], cloud)
                self._event("step", step=self.n_steps, skill_step=steps, query=name, t=obs["time"],
                            target=a[:3], grip=float(a[9]), sent=None if cfg.dry_run else safe.pos,
                            notes=list(safe.notes),
                            estimate=None if est is None else {n: est[n] for n in ("part_pos", "contact_pos") if n in est},
                            timing={"observe_s": round(t_obs - t0, 4), "policy_s": round(t_pol - t_obs, 4),
                                    "command_s": round(t_end - t_pol, 4), "total_s": round(wall, 4)},
                            frames=fname)
            if track and steps % track == 0:
                st = self.arm.state().check()
                self.planner.track(self._planner_frame(rgb=False), {"robot": st.robot_obs()})
            self._clock_check()
        skill = Skill(q.skill)
        judged = self.judge(q) if self.judge is not None else None
        rec = {"index": k, "skill": skill.name.lower(), "name": name, "steps": steps, "policy_done": bool(done),
               "judge": judged}
        self.rec.queries.append(rec)
        self._event("skill_end", sync=True, **rec)
        if cfg.clear_view and skill != Skill.GRASP:
            self._clear_view()
        return self.observe()


__all__ = ["DEPLOY_OUTCOMES", "DeployConfig", "DeployRecord", "Deployment"]


# ---------------------------------------------------------------------------- building a run
def planner_for(spec, low_level, client, segmenter=None, camera: str = "front"):
    """The planner of a deployment: facts and mark grounding from the low level's estimates on
    the rig's cloud (:func:`qdp.agent.hierarchy.planner_scene` for ``rendered``)."""
    return VlmPlanner(spec, client, segmenter=segmenter, config=PlannerConfig(camera=camera),
                      scene=planner_scene("rendered", low_level))


def low_level_for(spec, checkpoints: str, pose_refine: str | None = "icp-rig", device: str = "cpu", seed: int = 0,
                  robot: str = "panda"):
    """QDP on rig observations (``cloud="rendered"``: the rig pipeline's cloud; ``robot``: whose
    hand the refinement removes from it -- the arm's own: ``kinova_gen3`` on the Kinova)."""
    return build_low_level("qdp", spec, checkpoints, seed=seed, device=device, pose_refine=pose_refine, cloud="rendered",
                           robot=robot)


def sim_judge(arm: SimArm, spec) -> Callable:
    """The simulator's verdict for a simulated run's record: ``judge(query)`` ``{"success"}``
    by the skill's predicate, ``judge(None)`` ``{"legs_assembled", "task_success"}``. Reads
    the privileged observation (:meth:`~qdp.robot.sim.SimArm.judge_obs`); the loop never sees it."""

    def judge(q: Query | None) -> dict:
        obs = arm.judge_obs()
        if q is None:
            return {"legs_assembled": legs_assembled(spec, obs),
                    "task_success": bool(task_success(spec, scene_state_from_obs(obs)))}
        return {"success": bool(skill_succeeded(spec, obs, q))}

    return judge


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate ``k / n``."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (round(float(max(0.0, c - h)), 4), round(float(min(1.0, c + h)), 4))


__all__ += ["low_level_for", "planner_for", "sim_judge", "wilson_interval"]


# ---------------------------------------------------------------------------- simulated runs
@dataclass
class SimDeployConfig:
    """``qdp deploy --arm sim --rig sim``: seeded runs on the simulator behind the contracts.

    Attributes:
        furniture, randomness: the task and its randomness.
        checkpoints: QDP's model folder; pose_refine: its refinement (``icp-rig`` for rig clouds).
        backend, model, base_url: the planner (``offline``: the rule-based reasoner).
        episodes, seed: runs on seeds ``seed .. seed + episodes - 1``; workers: processes.
        calibration: a calibration file whose camera poses the rig reports (default: the
            simulator's exact ones); dry_run: never command the arm.
        safety: :class:`~qdp.robot.safety.SafetyConfig` fields; max_steps: per run.
        frames_every, max_frames_mb: what the log keeps of the frames.
    """

    furniture: str = "one_leg"
    randomness: str = "med"
    checkpoints: str = "checkpoints/qdp_cpu_square_table"
    pose_refine: str | None = "icp-rig"
    backend: str = "offline"
    model: str | None = None
    base_url: str | None = None
    episodes: int = 1
    seed: int = 0
    workers: int = 1
    calibration: str | None = None
    dry_run: bool = False
    safety: dict = field(default_factory=dict)
    max_steps: int = 5000
    frames_every: int = 5
    max_frames_mb: float = 50.0

    def __post_init__(self):
        if self.furniture not in ("one_leg", "square_table"):
            raise ValueError(f"unknown furniture {self.furniture!r}; choose one_leg or square_table")
        if self.episodes < 1 or self.workers < 1:
            raise ValueError("episodes and workers must be at least 1")
        if self.backend not in ("offline", "openai"):
            raise ValueError(f"unknown planner backend {self.backend!r}; choose offline or openai")
        SafetyConfig(**self.safety)  # bad limits fail here, not in a worker

    def seeds(self) -> list[int]:
        return [self.seed + k for k in range(self.episodes)]


_SIM = None


def _sim_worker(cfg_d: dict) -> None:
    import torch

    torch.set_num_threads(1)
    global _SIM
    cfg = SimDeployConfig(**cfg_d)
    env = AssemblyEnv(furniture=cfg.furniture, randomness=cfg.randomness, max_episode_steps=10**7)
    spec = env.furniture
    low = low_level_for(spec, cfg.checkpoints, cfg.pose_refine)
    client = OpenAIClient(model=cfg.model, base_url=cfg.base_url) if cfg.backend == "openai" else RuleBasedPlanner()
    calib = RigCalibration.load(cfg.calibration) if cfg.calibration else None
    arm, rig = SimArm(env), SimRig(env, calibration=calib)
    target = (calib.stabilize_target if calib is not None and calib.stabilize_target is not None
              else rig.sim_calibration().stabilize_target)
    _SIM = (cfg, env, spec, low, client, arm, rig, target)


def _sim_run(seed: int, log_dir: str | None) -> dict:
    cfg, env, spec, low, client, arm, rig, target = _SIM
    planner = planner_for(spec, low, client)
    arm.reset(seed)
    log = None
    if log_dir is not None:
        log = DeployLog(log_dir, {"arm": "sim", "rig": "sim", "seed": seed, "config": asdict(cfg),
                                  "safety": asdict(SafetyConfig(**cfg.safety))},
                        max_frames_mb=cfg.max_frames_mb, frames_every=cfg.frames_every)
    dep = Deployment(arm, rig, planner, low, target, SafetyConfig(**cfg.safety),
                     DeployConfig(max_steps=cfg.max_steps, dry_run=cfg.dry_run), log=log, judge=sim_judge(arm, spec))
    return dep.run(seed).as_dict()


def summarize_runs(cfg: SimDeployConfig, records: list[dict]) -> dict:
    """Success rate with its 95 % Wilson interval, outcomes, per-skill tallies by the judge,
    safety counters and step timings over the runs."""
    n = len(records)
    ok = sum(bool((r.get("judge") or {}).get("task_success")) for r in records)
    per_skill: dict = {}
    for r in records:
        for q in r["queries"]:
            d = per_skill.setdefault(q["skill"], {"attempts": 0, "successes": 0})
            d["attempts"] += 1
            d["successes"] += int(bool((q.get("judge") or {}).get("success")))
    walls = [r["step_wall_s"]["median"] for r in records if r.get("step_wall_s")]
    safety: dict = {}
    for r in records:
        for k, v in r["safety"].items():
            safety[k] = safety.get(k, 0) + v
    return {"schema": "qdp-deploy-sim", "schema_version": 1, "config": asdict(cfg), "episodes": n,
            "task_success": round(ok / max(n, 1), 4), "task_success_ci95": wilson_interval(ok, n),
            "outcomes": {o: sum(r["outcome"] == o for r in records) for o in DEPLOY_OUTCOMES},
            "per_skill": per_skill, "safety": safety,
            "step_wall_s_median_of_runs": round(float(np.median(walls)), 4) if walls else None,
            "per_episode": [{"seed": r["seed"], "outcome": r["outcome"], "task_success": (r.get("judge") or {}).get("task_success"),
                             "queries": [q["name"] + ("" if (q.get("judge") or {}).get("success") else " (failed)")
                                         for q in r["queries"]], "steps": r["steps"], "stop_reason": r["stop_reason"]}
                            for r in sorted(records, key=lambda r: r["seed"])]}


def deploy_sim(cfg: SimDeployConfig, log_root: str | Path, out: str | Path | None = None,
               progress: Callable[[str], None] | None = None) -> dict:
    """Run (or resume) the seeded simulated deployments: one log per seed under
    ``log_root/seed_<s>/``; a seed whose log has finished is not run again (its record is read
    from the log), a log cut off by a kill is moved aside to ``seed_<s>.interrupted-<k>`` and
    the seed run again. Writes the summary to ``out`` (JSON) when given."""
    root = Path(log_root)
    root.mkdir(parents=True, exist_ok=True)
    records, todo = [], []
    for s in cfg.seeds():
        d = root / f"seed_{s}"
        if is_deploy_log(d):
            meta, _ = read_log(d)
            if meta.get("status") == "finished" and "record" in meta:
                if _run_key(meta.get("config") or {}) != _run_key(json.loads(json.dumps(asdict(cfg)))):
                    raise ValueError(f"{d} holds a run of another configuration; give another --log folder")
                records.append(meta["record"])
                continue
            k = 0
            while (root / f"seed_{s}.interrupted-{k}").exists():
                k += 1
            d.rename(root / f"seed_{s}.interrupted-{k}")
        todo.append(s)
    if todo:
        w = max(1, min(cfg.workers, len(todo)))
        with worker_pool(w, _sim_worker, (asdict(cfg),),
                         what=f"{root} keeps the finished runs; run the same command again to resume") as (ex, stop):
            from concurrent.futures import as_completed

            futs = {ex.submit(_sim_run, s, str(root / f"seed_{s}")): s for s in todo}
            for fu in as_completed(futs):
                r = fu.result()
                with stop.commit():
                    _keep_record(root / f"seed_{futs[fu]}", r)
                records.append(r)
                if progress is not None:
                    progress(f"seed {r['seed']}: {r['outcome']}, task {'ok' if (r['judge'] or {}).get('task_success') else 'failed'}"
                             f", {len(r['queries'])} queries, {r['steps']} steps, step {r['step_wall_s'].get('median')} s")
    res = summarize_runs(cfg, records)
    if out is not None:
        write_json_atomic(out, res)
    return res


def _run_key(cfg_d: dict) -> dict:
    """The fields that make a run: all but how many seeds and workers."""
    return {k: v for k, v in cfg_d.items() if k not in ("episodes", "workers", "seed")}


def _keep_record(folder: Path, rec: dict) -> None:
    meta, _ = read_log(folder)
    meta["record"] = rec
    write_json_atomic(folder / "meta.json", meta)


__all__ += ["SimDeployConfig", "deploy_sim", "summarize_runs"]
