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
from typing import Protocol


from qdp.assembly.skills import SKILL_TIMEOUTS, Query, Skill
from qdp.planner.benchmark import query_name
from qdp.assembly.predicates import assembled_pairs, scene_state_from_obs
from qdp.evaluation.perturbations import clear_view
from qdp.evaluation.policies import PolicyChoice, build_policy
from qdp.rollout.runner import PolicyBatch, run_episodes
from qdp.common.errors import SafeStop
from qdp.evaluation.deployable import PROPRIOCEPTION, check_cloud, rig_pipeline
from qdp.perception.frames import RigCloud
from qdp.planner.loop import PlannerAnswerError
from qdp.policies.qdp.scene import EstimatedScene, SceneEstimator

OUTCOMES = ("success", "planner_done", "invalid_answer", "no_progress", "query_limit", "step_limit", "sim_unstable",
            "safe_stop")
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
        skill_timeouts: control-step budget per skill (default: :data:`qdp.assembly.skills.SKILL_TIMEOUTS`).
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

    def __init__(self, planner, low_level, config: AgentConfig | None = None, make_observer=None):
        self.planner, self.low = planner, low_level
        self.config = config or AgentConfig()
        self.make_observer = make_observer
        self._observers: dict = {}

    def run_episode(self, env, seed: int, options: dict | None = None,
                    observer: EpisodeObserver | None = None) -> HierarchyEpisode:
        """Reset ``env`` with ``seed`` and run the hierarchy until the episode ends."""
        rig = None
        if self.make_observer is not None:  # the deployable path: the low level and planner see the rig only
            if id(env) not in self._observers:
                self._observers[id(env)] = self.make_observer(env)
            rig = self._observers[id(env)]
        job = _HierarchyRun(self, seed, options, observer, rig)
        observers = None if rig is None else [rig]
        (ep,) = run_episodes([env], PolicyBatch.of(self.low), [job], observers=observers)
        self.last_obs = job.last_obs  # the final observation, for a closing picture
        return ep


class _HierarchyRun:
    """One hierarchy episode as the runner's :class:`~qdp.rollout.runner.Episode`: the planner
    names each query, the low level is reset per query, the hand clears the view after a skill."""

    def __init__(self, agent: HierarchicalAgent, seed: int, options: dict | None, observer, rig=None):
        self.agent, self.seed, self.options, self.observer = agent, int(seed), options, observer
        self.rig = rig  # on the deployable path: obs -> rig observation, for the planner too
        self.cfg = agent.config
        self.timeouts = {**SKILL_TIMEOUTS, **(self.cfg.skill_timeouts or {})}

    def begin(self, slot: int, env, policies) -> dict:
        self.t0 = time.perf_counter()
        self.env, self.u = env, env.unwrapped
        self.spec = self.u.furniture
        self.cam = self.agent.planner.config.camera
        self.low = policies.instance(slot)
        self.k, self.stop, self.track = 0, False, 0
        obs, _ = env.reset(seed=self.seed, options=self.options)
        self.ep = HierarchyEpisode(self.seed, self.spec.name, "query_limit", False, 0, len(self.spec.targets), 0)
        try:
            self.agent.planner.reset(self.u.render_camera(self.cam), self._planner_obs(obs))
        except PlannerAnswerError as e:
            self.ep.outcome, self.ep.planner_errors, self.stop = "invalid_answer", list(e.errors), True
        except SafeStop as e:
            self.ep.outcome, self.ep.planner_errors, self.stop = "safe_stop", [str(e)], True
        return obs

    def _planner_obs(self, obs: dict) -> dict:
        """What the planner reads besides its camera image: the environment's observation (the
        paper's protocol) or, on the deployable path, the rig observation (raises
        :class:`~qdp.common.errors.SafeStop` on bad frames)."""
        return obs if self.rig is None else self.rig(obs)

    def next_query(self, obs: dict) -> Query | None:
        if self.stop or self.k >= self.cfg.max_queries:
            return None
        planner = self.agent.planner
        try:
            q = planner.next_query(self.u.render_camera(self.cam), self._planner_obs(obs))
        except PlannerAnswerError as e:
            self.ep.outcome, self.ep.planner_errors = "invalid_answer", list(e.errors)
            return None
        except SafeStop as e:
            self.ep.outcome, self.ep.planner_errors = "safe_stop", [str(e)]
            return None
        if self.observer is not None:
            self.observer.on_decision(planner, q)
        if q is None:
            self.ep.outcome = "planner_done"
            return None
        if self.ep.steps >= self.cfg.max_steps:
            self.ep.outcome = "step_limit"
            return None
        if self.k > 0 and getattr(self.low, "tracks_parts", False):  # same episode: keep the parts' tracks
            self.low.reset(seed=self.seed * 1000 + self.k, keep_tracks=True)
        else:
            self.low.reset(seed=self.seed * 1000 + self.k)  # a new skill: fresh history and queue
        self.track = self.cfg.track_every if q.skill in (Skill.GRASP, Skill.INSERT) else 0
        return q

    def budget(self, q: Query) -> int:
        return min(self.timeouts[Skill(q.skill)], self.cfg.max_steps - self.ep.steps)

    def before_step(self, env, obs: dict, action, q: Query, k: int) -> None:
        if self.observer is not None:
            self.observer.on_step(env, obs, q, k)

    def after_step(self, env, obs: dict, q: Query, k: int) -> None:
        if self.track and k % self.track == 0:  # follows the masks; the scene view of the decision is kept
            seen = obs if self.rig is None else {"robot": {n: obs["robot"][n] for n in PROPRIOCEPTION if n in obs["robot"]}}
            self.agent.planner.track(self.u.render_camera(self.cam, rgb=False), seen)

    def end_skill(self, out, env, obs: dict) -> tuple[dict, bool]:
        spec, cfg = self.spec, self.cfg
        self.ep.steps += out.steps
        last = self.agent.planner.steps[-1].parsed or {}
        rec = QueryRecord(self.k, out.skill, spec.parts[out.part].name,
                          spec.contacts[out.contact].name if out.contact >= 0 else None,
                          query_name(spec, Query(Skill.parse(out.skill), out.part, out.contact)),
                          out.success, out.steps, out.policy_done, str(last.get("reasoning", "")), out.est_error_mm)
        self.ep.queries.append(rec)
        self.k += 1
        if out.cause in ("sim_unstable", "safe_stop"):
            self.ep.outcome = out.cause
            return obs, False
        if cfg.clear_view and Skill.parse(out.skill) != Skill.GRASP:
            obs = clear_view(env, obs)
        if self.observer is not None:
            self.observer.on_skill_end(rec, env, obs)
        tail = self.ep.queries[-cfg.max_failures:]
        if len(tail) == cfg.max_failures and not any(r.success for r in tail):
            self.ep.outcome = "no_progress"
            return obs, False
        return obs, True

    def finish(self, env, obs: dict, unstable: bool, success: bool) -> HierarchyEpisode:
        ep = self.ep
        self.last_obs = obs
        ep.legs_assembled = legs_assembled(self.spec, obs)
        ep.success = ep.outcome != "sim_unstable" and success
        if ep.outcome == "planner_done" and ep.success:
            ep.outcome = "success"
        ep.wall_time_s = round(time.perf_counter() - self.t0, 2)
        return ep


DEFAULT_POSE_REFINE = "icp"
"""The QDP low level refines the encoder's estimates by fitting the parts' meshes
(:mod:`qdp.policies.qdp.refine`) unless told ``pose_refine=None``."""


def planner_scene(cloud: str, low_level):
    """The planner's scene provider for a cloud setting: None (the truth: the paper's protocol)
    for ``synthetic``; for ``rendered`` an :class:`~qdp.policies.qdp.scene.EstimatedScene` over
    the low level's own encoder and refiner on the rig pipeline's cloud (the deployable path:
    the planner's facts and mark grounding from perception)."""
    if check_cloud(cloud) == "synthetic":
        return None
    enc = getattr(low_level, "encoder", None)
    if enc is None:
        raise ValueError("the planner's deployable path estimates the scene with QDP's encoder; the low level "
                         f"{type(low_level).__name__} has none: use the qdp low level with --cloud rendered, "
                         "or --cloud synthetic")
    n = enc.cfg.n_points
    return EstimatedScene(SceneEstimator.from_policy(low_level), RigCloud(rig_pipeline(n, enc.cfg.table), n))


def low_level_choice(kind: str, checkpoints: str | None = None, seed: int = 0, device: str = "cpu",
                     pose_refine: str | None = DEFAULT_POSE_REFINE, cloud: str = "synthetic", robot: str = "panda"):
    """The :class:`~qdp.evaluation.policies.PolicyChoice` of a low level (the refinement only for
    QDP; ``cloud``: :mod:`qdp.evaluation.deployable`, ``synthetic`` for the expert and QDP-A;
    ``robot``: the simulated arm, whose gripper the clouds show)."""
    return PolicyChoice(kind, None if kind == "expert" else checkpoints, seed=seed, device=device,
                        pose_refine=pose_refine if kind == "qdp" else None,
                        cloud=cloud if kind in ("qdp", "bc", "dp3") else "synthetic", robot=robot)


def build_low_level(kind: str, spec, checkpoints: str | None = None, seed: int = 0, device: str = "cpu",
                    pose_refine: str | None = DEFAULT_POSE_REFINE, cloud: str = "synthetic", robot: str = "panda"):
    """The low-level policy ``kind`` for the hierarchy (one environment), from the one policy
    factory (:func:`qdp.evaluation.policies.policy_factory`).

    Args:
        kind: ``"qdp"`` (encoder + decoders: the full system), ``"qdp-a"`` (decoders on the
            simulator's true states), ``"bc"``, ``"dp3"``, or ``"expert"`` (the scripted FSM).
        checkpoints: a folder with ``encoder/`` and ``decoder_<skill>/`` model folders (a
            ``qdp train`` run folder or a shipped ``checkpoints/...`` folder); for BC and DP3 one
            with ``bc/`` or ``dp3/``.
    """
    return build_policy(low_level_choice(kind, checkpoints, seed, device, pose_refine, cloud, robot), spec)


__all__ = ["AgentConfig", "EpisodeObserver", "HierarchicalAgent", "HierarchyEpisode", "OUTCOMES", "QueryRecord",
           "build_low_level", "legs_assembled", "low_level_choice", "planner_scene", "query_name"]
