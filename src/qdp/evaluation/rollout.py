"""Running a policy through a task's query sequence, skill by skill."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

from qdp.assembly.predicates import scene_state_from_obs, skill_succeeded, task_success
from qdp.assembly.skills import Query, Skill

DEFAULT_SKILL_TIMEOUTS = {Skill.STABILIZE: 300, Skill.GRASP: 150, Skill.INSERT: 150, Skill.SCREW: 450}
"""Control-step budget per skill (10 Hz)."""


@dataclass
class SkillOutcome:
    skill: str
    part: int
    contact: int
    success: bool
    steps: int
    policy_done: bool
    cause: str | None = None
    """Why a failed skill failed: ``pose_estimation``, ``manipulation`` or ``sim_unstable``
    (None for a success, or when the policy gives no diagnostics)."""
    est_error_mm: dict | None = None
    """Mean estimation errors during the skill (privileged diagnostics of QDP), mm."""


@dataclass
class EpisodeResult:
    """One episode: per-skill outcomes in execution order (chained: a skill runs only if the
    previous one succeeded), whole-task success and total steps."""

    seed: int
    order: list[tuple[int, int]]
    outcomes: list[SkillOutcome] = field(default_factory=list)
    success: bool = False
    steps: int = 0
    sim_unstable: bool = False

    def as_dict(self) -> dict:
        return asdict(self)


StepHook = Callable[[dict, np.ndarray, Query, bool], None]
"""``hook(obs, action, query, first_step_of_query)``, called just before ``env.step(action)``."""


def run_task(env, policy, queries: list[Query], *, seed: int, order: list[tuple[int, int]],
             obs: dict, skill_timeouts: dict | None = None, on_step: StepHook | None = None,
             stop_on_failure: bool = True) -> tuple[EpisodeResult, dict]:
    """Execute ``queries`` from observation ``obs`` (right after ``env.reset``).

    Each skill runs until the policy's own terminal check says done or its time-out, then is
    judged by the shared predicate (:func:`qdp.assembly.predicates.skill_succeeded`).
    Returns the result and the last observation.
    """
    spec = env.unwrapped.furniture
    timeouts = {**DEFAULT_SKILL_TIMEOUTS, **(skill_timeouts or {})}
    result = EpisodeResult(seed=seed, order=[(int(a), int(b)) for a, b in order])
    for q in queries:
        steps, done, first = 0, False, True
        while steps < timeouts[Skill(q.skill)]:
            if policy.done(obs, q):
                done = True
                break
            action = policy.act(obs, q)
            if on_step is not None:
                on_step(obs, action, q, first)
            obs, _, terminated, truncated, info = env.step(action)
            first = False
            steps += 1
            if info["sim_unstable"]:
                result.sim_unstable = True
                break
            if truncated:
                break
        ok = (not result.sim_unstable) and skill_succeeded(spec, obs, q)
        result.outcomes.append(SkillOutcome(Skill(q.skill).name.lower(), q.part, q.contact, bool(ok), steps, done))
        result.steps += steps
        if result.sim_unstable or (stop_on_failure and not ok):
            break

    result.success = (not result.sim_unstable) and task_success(spec, scene_state_from_obs(obs))
    return result, obs
