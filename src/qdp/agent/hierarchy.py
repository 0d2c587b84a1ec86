"""The hierarchy of the paper: the planner chooses a query, the low level executes it, repeat.

:class:`HierarchicalAgent` closes the loop of the paper's Fig. 2 on one environment:

1. at reset the planner's camera image is segmented, marked (Set-of-Mark) and the components
   are identified (:meth:`~qdp.planner.loop.VlmPlanner.reset`);
2. the planner names the next query (skill, part, contact) from the current annotated image and
   its interaction history (:meth:`~qdp.planner.loop.VlmPlanner.next_query`);
3. the low-level policy (QDP, QDP-A, a baseline or the scripted expert: anything with the
   :class:`~qdp.policies.base.Policy` contract) runs the skill until its own terminal check or
   the skill's time-out;
4. the empty hand moves out of the camera's way (after every skill but grasp, which holds a
   leg), and the planner looks again — a failed skill is simply seen in the next image (a
   dropped leg lies on the table again) and re-planned, which is what VLM-PC is for.

The episode ends when the planner says ``done``, when it gives no acceptable answer, at the
query or step budget, or when the simulation goes unstable. Skill success is also judged by the
simulator's privileged predicates (:func:`qdp.assembly.predicates.skill_succeeded`) — only for the
record: neither level sees it.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

import qdp
from qdp.assembly.predicates import assembled_pairs, scene_state_from_obs, skill_succeeded, task_success
from qdp.assembly.skills import Query, Skill
from qdp.evaluation.rollout import DEFAULT_SKILL_TIMEOUTS
from qdp.expert.policy import ExpertPolicy
from qdp.perception import SyntheticCloud
from qdp.planner.evaluation import clear_view
from qdp.planner.loop import PlannerAnswerError
from qdp.policies.chunk_policy import ChunkPolicy
from qdp.policies.qdp.refine import refine_config
from qdp.policies.qdp.runtime import QdpPolicy
from qdp.policies.registry import load_model

OUTCOMES = ("success", "planner_done", "invalid_answer", "no_progress", "query_limit", "step_limit", "sim_unstable")
"""How an episode ends: ``success`` (the planner said done and the furniture is assembled),
``planner_done`` (it said done too early), ``invalid_answer`` (no acceptable planner answer),
``no_progress`` (``max_failures`` executed skills in a row failed: the low level cannot do what
is asked — e.g. its estimate says a skill is done that the planner sees undone, or every leg
left has fallen over, which the demonstrations never grasp),
``query_limit`` / ``step_limit`` (budgets), ``sim_unstable``."""


@dataclass
class AgentConfig:
    """Budgets and behaviour of the hierarchy.

    Attributes:
        max_queries: planner decisions per episode (a square_table needs 13 without failures).
        max_steps: control steps per episode (10 Hz; the scripted expert needs ~1200–1400 for a
            square_table).
        skill_timeouts: control-step budget per skill (default: :data:`DEFAULT_SKILL_TIMEOUTS`).
        clear_view: move the empty hand up out of the image before the planner looks.
        track_every: during grasp and insert (the skills that carry a leg far) give the planner's
            mask tracker a frame every this many steps, so mark ids stay with their parts (0: never).
        max_failures: end the episode (``no_progress``) when this many executed skills in a row
            have failed (by the simulator's predicates).
    """

    max_queries: int = 30
    max_steps: int = 5000
    skill_timeouts: dict | None = None
    clear_view: bool = True
    track_every: int = 10
    max_failures: int = 4

    def __post_init__(self):
        if self.max_queries < 1 or self.max_steps < 1:
            raise ValueError(f"max_queries and max_steps must be >= 1, got {self.max_queries}, {self.max_steps}")
        if self.max_failures < 1:
            raise ValueError(f"max_failures must be >= 1, got {self.max_failures}")
        if self.track_every < 0:
            raise ValueError(f"track_every must be >= 0, got {self.track_every}")


@dataclass
class QueryRecord:
    """One executed query."""

    index: int
    skill: str
    part: str
    contact: str | None
    name: str                  # "insert leg2 -> hole3"
    success: bool              # the privileged predicate (for the record only)
    steps: int
    policy_done: bool          # the low level's own terminal check fired (else: time-out)
    reasoning: str = ""
    est_error_mm: dict | None = None


@dataclass
class HierarchyEpisode:
    """One episode of the hierarchy."""

    seed: int
    furniture: str
    outcome: str
    success: bool
    legs_assembled: int
    n_targets: int
    steps: int
    queries: list[QueryRecord] = field(default_factory=list)
    planner_errors: list[str] = field(default_factory=list)
    wall_time_s: float = 0.0

    def per_skill(self) -> dict:
        """``{skill: {"attempts", "successes"}}`` over the executed queries."""
        out = {s.name.lower(): {"attempts": 0, "successes": 0} for s in Skill}
        for q in self.queries:
            out[q.skill]["attempts"] += 1
            out[q.skill]["successes"] += int(q.success)
        return out

    def as_dict(self) -> dict:
        d = asdict(self)
        d["per_skill"] = self.per_skill()
        return d


class EpisodeObserver(Protocol):
    """What :meth:`HierarchicalAgent.run_episode` reports as it goes (a video writer, a log).

    ``on_decision`` gets the planner after each decision (its last :class:`PlanStep` holds the
    annotated image and the answer; ``query`` is None for done); ``on_step`` gets every control
    step of a skill (``k`` its index within the skill), ``on_skill_end`` the finished record.
    """

    def on_decision(self, planner, query: Query | None) -> None: ...

    def on_step(self, env, obs: dict, query: Query, k: int) -> None: ...

    def on_skill_end(self, record: QueryRecord, env, obs: dict) -> None: ...


def query_name(spec, q: Query | None) -> str:
    """``"insert leg1 -> hole2"`` (part and contact names)."""
    if q is None:
        return "done"
    out = f"{Skill(q.skill).name.lower()} {spec.parts[q.part].name}"
    return out + (f" -> {spec.contacts[q.contact].name}" if q.contact >= 0 else "")


def legs_assembled(spec, obs: dict) -> int:
    """Number of the furniture's target legs assembled (screwed tight), in distinct holes."""
    pairs = assembled_pairs(spec, scene_state_from_obs(obs))
    holes = {pairs[spec.part_id(n)] for n in spec.targets if spec.part_id(n) in pairs}
    return len(holes)


class HierarchicalAgent:
    """The planner over a low-level policy, on one environment.

    Args:
        planner: a :class:`~qdp.planner.loop.VlmPlanner` (any backend).
        low_level: a :class:`~qdp.policies.base.Policy` (``reset(seed)``, ``act``, ``done``).
        config: :class:`AgentConfig`.
    """

    def __init__(self, planner, low_level, config: AgentConfig | None = None):
        self.planner, self.low = planner, low_level
        self.config = config or AgentConfig()

    def run_episode(self, env, seed: int, options: dict | None = None,
                    observer: EpisodeObserver | None = None) -> HierarchyEpisode:
        """Reset ``env`` with ``seed`` and run the hierarchy until the episode ends."""
        t0 = time.perf_counter()
        cfg = self.config
        u = env.unwrapped
        spec = u.furniture
        cam = self.planner.config.camera
        timeouts = {**DEFAULT_SKILL_TIMEOUTS, **(cfg.skill_timeouts or {})}
        obs, _ = env.reset(seed=seed, options=options)
        ep = HierarchyEpisode(seed, spec.name, "query_limit", False, 0, len(spec.targets), 0)
        try:
            self.planner.reset(u.render_camera(cam), obs)
        except PlannerAnswerError as e:
            ep.outcome, ep.planner_errors = "invalid_answer", list(e.errors)
            return self._finish(ep, spec, obs, t0)
        for k in range(cfg.max_queries):
            try:
                q = self.planner.next_query(u.render_camera(cam), obs)
            except PlannerAnswerError as e:
                ep.outcome, ep.planner_errors = "invalid_answer", list(e.errors)
                break
            if observer is not None:
                observer.on_decision(self.planner, q)
            if q is None:
                ep.outcome = "planner_done"
                break
            if ep.steps >= cfg.max_steps:
                ep.outcome = "step_limit"
                break
            if k > 0 and getattr(self.low, "tracks_parts", False):  # same episode: keep the parts' tracks
                self.low.reset(seed=int(seed) * 1000 + k, keep_tracks=True)
            else:
                self.low.reset(seed=int(seed) * 1000 + k)  # a new skill: fresh history and queue
            steps, done, unstable = 0, False, False
            budget = min(timeouts[Skill(q.skill)], cfg.max_steps - ep.steps)
            track = cfg.track_every if q.skill in (Skill.GRASP, Skill.INSERT) else 0
            while steps < budget:
                if self.low.done(obs, q):
                    done = True
                    break
                action = self.low.act(obs, q)
                if observer is not None:
                    observer.on_step(env, obs, q, steps)
                obs, _, _, _, info = env.step(action)
                steps += 1
                if track and steps % track == 0:
                    self.planner.track(u.render_camera(cam, rgb=False), obs)
                if info["sim_unstable"]:
                    unstable = True
                    break
            ep.steps += steps
            diag = self.low.skill_diagnostics(0) if hasattr(self.low, "skill_diagnostics") else None
            last = self.planner.steps[-1].parsed or {}
            rec = QueryRecord(k, Skill(q.skill).name.lower(), spec.parts[q.part].name,
                              spec.contacts[q.contact].name if q.contact >= 0 else None, query_name(spec, q),
                              bool(not unstable and skill_succeeded(spec, obs, q)), steps, done,
                              str(last.get("reasoning", "")), diag)
            ep.queries.append(rec)
            if unstable:
                ep.outcome = "sim_unstable"
                break
            if cfg.clear_view and q.skill != Skill.GRASP:
                obs = clear_view(env, obs)
            if observer is not None:
                observer.on_skill_end(rec, env, obs)
            tail = ep.queries[-cfg.max_failures:]
            if len(tail) == cfg.max_failures and not any(r.success for r in tail):
                ep.outcome = "no_progress"
                break
        return self._finish(ep, spec, obs, t0)

    def _finish(self, ep: HierarchyEpisode, spec, obs: dict, t0: float) -> HierarchyEpisode:
        self.last_obs = obs  # the final observation, for a closing picture
        ep.legs_assembled = legs_assembled(spec, obs)
        ep.success = ep.outcome != "sim_unstable" and task_success(spec, scene_state_from_obs(obs))
        if ep.outcome == "planner_done" and ep.success:
            ep.outcome = "success"
        ep.wall_time_s = round(time.perf_counter() - t0, 2)
        return ep


DEFAULT_POSE_REFINE = "icp"
"""The QDP low level refines the encoder's estimates by fitting the parts' meshes
(:mod:`qdp.policies.qdp.refine`) unless told ``pose_refine=None``."""


def build_low_level(kind: str, spec, checkpoints: str | None = None, seed: int = 0, device: str = "cpu",
                    pose_refine: str | None = DEFAULT_POSE_REFINE):
    """The low-level policy ``kind`` for the hierarchy.

    Args:
        kind: ``"qdp"`` (encoder + decoders: the full system), ``"qdp-a"`` (decoders on the
            simulator's true states), ``"bc"``, ``"dp3"``, or ``"expert"`` (the scripted FSM).
        checkpoints: a folder with ``encoder/`` and ``decoder_<skill>/`` model folders (a
            ``qdp train`` run folder or a shipped ``checkpoints/...`` folder); for BC and DP3 one
            with ``bc/`` or ``dp3/``.
    """
    from pathlib import Path

    if kind == "expert":
        return ExpertPolicy(spec, seed=seed)
    if kind not in ("qdp", "qdp-a", "bc", "dp3"):
        raise ValueError(f"unknown low level {kind!r}; choose qdp, qdp-a, bc, dp3 or expert")
    if checkpoints is None:
        raise ValueError(f"low level {kind!r} needs a checkpoint folder (--checkpoints)")
    root = resolve_checkpoints(checkpoints)
    if not root.is_dir():
        raise FileNotFoundError(f"checkpoint folder {root} does not exist; train with `qdp train` or use the "
                                f"shipped checkpoints/ folder")

    if kind in ("bc", "dp3"):
        model = load_model(_need(root / kind), kind, device=device)
        cs = SyntheticCloud(spec, n_points=model.cfg.n_points, table=model.cfg.table, seed=seed)
        return ChunkPolicy(spec, model, cs, seed=seed)

    decs = {s: load_model(_need(root / f"decoder_{s.name.lower()}"), "qdp-decoder", device=device) for s in Skill}
    enc = None if kind == "qdp-a" else load_model(_need(root / "encoder"), "qdp-encoder", device=device)

    refine = refine_config(pose_refine) if kind == "qdp" else None
    return QdpPolicy(spec, decs, enc, seed=seed, device=device, refine=refine)


def resolve_checkpoints(path) -> "Path":
    """``path`` as given, or, when it is relative and absent, under the source checkout (so
    ``checkpoints/...`` works from any working directory of an editable install)."""
    p = Path(path)
    if p.exists() or p.is_absolute():
        return p
    repo = Path(qdp.__file__).resolve().parents[2]
    return repo / p if (repo / p).exists() else p


def _need(path):
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: the checkpoint folder needs it (train it with `qdp train`)")
    return path


__all__ = ["AgentConfig", "EpisodeObserver", "HierarchicalAgent", "HierarchyEpisode", "OUTCOMES", "QueryRecord",
           "build_low_level", "legs_assembled", "query_name"]
