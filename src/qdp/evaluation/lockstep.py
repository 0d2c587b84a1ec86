"""Roll-outs of several environments stepped in lockstep in one process, so a learned policy's
inference runs batched across them (one encoder call for all clouds, one decoder call per skill).

Each environment runs its own episode: reset with its seed, a random executable order drawn with
the same seed, the task's queries skill by skill. A skill ends when the policy's terminal check
says so or at its time-out, and is judged by the shared predicate; a failed skill ends the
episode (chained success, as in the paper's Table 1). Policies that have ``act_batch`` serve all
environments with one instance; others get one instance per environment.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from qdp.assembly.predicates import scene_state_from_obs, skill_succeeded, task_success
from qdp.assembly.skills import Skill
from qdp.evaluation.rollout import DEFAULT_SKILL_TIMEOUTS, EpisodeResult, SkillOutcome
from qdp.expert.policy import random_assembly_order, task_queries


@dataclass
class _Run:
    env: object
    seed: int = -1
    queries: list | None = None
    k: int = 0
    steps: int = 0
    obs: dict | None = None
    result: EpisodeResult | None = None
    active: bool = False


POSE_ERROR_MM = 5.0
"""A failed skill whose mean part or contact position estimate was off by more than this (mm) is
attributed to pose estimation, otherwise to manipulation."""


def default_setup(env, seed: int):
    """Reset with ``seed``, draw a random executable order with the same seed: ``(obs, queries, order)``."""
    spec = env.unwrapped.furniture
    obs, _ = env.reset(seed=seed)
    order = random_assembly_order(spec, np.random.default_rng(seed), parts=obs["parts"])
    return obs, task_queries(spec, order), order


def failure_cause(ok: bool, unstable: bool, diag: dict | None) -> str | None:
    if ok:
        return None
    if unstable:
        return "sim_unstable"
    if not diag:
        return "manipulation"
    worst = max(v for v in diag.values() if v is not None)
    return "pose_estimation" if worst > POSE_ERROR_MM else "manipulation"


def run_lockstep(make_env: Callable[[], object], make_policy: Callable[[int], object], seeds: list[int],
                 n_envs: int = 4, skill_timeouts: dict | None = None, progress: bool = True,
                 on_episode: Callable[[EpisodeResult], None] | None = None, setup=default_setup,
                 before_step: Callable | None = None, on_step: Callable | None = None) -> list[EpisodeResult]:
    """Run one episode per seed over ``n_envs`` environments; results in seed order.

    ``make_policy(n_envs)`` returns a policy with ``act_batch(obs_list, queries, envs)``,
    ``done(obs, query, env)`` and ``reset_env(env, seed)``, or a plain policy (one per env).
    ``setup(env, seed) -> (obs, queries, order)`` starts an episode (default: reset + random
    order). ``before_step(slot, env, seed, query, step_in_skill)`` runs before every step (for
    perturbations, video frames); it may return a new observation (e.g. after moving a part).
    ``on_step(slot, env, seed, query, obs, action)`` sees each observation and the action about
    to be applied to it (for recording the states a policy visits).
    """
    timeouts = {**DEFAULT_SKILL_TIMEOUTS, **(skill_timeouts or {})}
    n_envs = max(1, min(n_envs, len(seeds)))
    runs = [_Run(make_env()) for _ in range(n_envs)]
    spec = runs[0].env.unwrapped.furniture
    batched = make_policy(n_envs)
    if not hasattr(batched, "act_batch"):
        policies = [batched] + [make_policy(1) for _ in range(n_envs - 1)]
        batched = None
    todo = list(seeds)
    results: dict[int, EpisodeResult] = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(seeds), desc="episodes", dynamic_ncols=True)
    t0 = time.perf_counter()

    def start(e: int) -> None:
        r = runs[e]
        if not todo:
            r.active = False
            return
        r.seed = int(todo.pop(0))
        r.obs, r.queries, order = setup(r.env, r.seed)
        r.k, r.steps, r.active = 0, 0, True
        r.result = EpisodeResult(seed=r.seed, order=[(int(a), int(b)) for a, b in order])
        if batched is not None:
            batched.reset_env(e, r.seed)
        else:
            policies[e].reset(r.seed)

    def finish_skill(e: int, policy_done: bool) -> None:
        r = runs[e]
        q = r.queries[r.k]
        ok = (not r.result.sim_unstable) and skill_succeeded(spec, r.obs, q)
        diag = batched.skill_diagnostics(e) if batched is not None and hasattr(batched, "skill_diagnostics") else None
        r.result.outcomes.append(SkillOutcome(Skill(q.skill).name.lower(), int(q.part), int(q.contact), bool(ok),
                                              int(r.steps), bool(policy_done),
                                              failure_cause(ok, r.result.sim_unstable, diag), diag))
        r.result.steps += r.steps
        r.k, r.steps = r.k + 1, 0
        if not ok or r.k >= len(r.queries):
            r.result.success = (not r.result.sim_unstable) and task_success(spec, scene_state_from_obs(r.obs))
            results[r.seed] = r.result
            if on_episode is not None:
                on_episode(r.result)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(success=f"{sum(x.success for x in results.values())}/{len(results)}",
                                ep_per_min=f"{len(results) / (time.perf_counter() - t0) * 60:.1f}")
            start(e)

    for e in range(n_envs):
        start(e)
    while any(r.active for r in runs):
        # terminal checks and time-outs
        for e, r in enumerate(runs):
            while r.active:
                q = r.queries[r.k]
                pol_done = batched.done(r.obs, q, env=e) if batched is not None else policies[e].done(r.obs, q)
                if pol_done or r.steps >= timeouts[Skill(q.skill)]:
                    finish_skill(e, pol_done)
                else:
                    break
        live = [e for e, r in enumerate(runs) if r.active]
        if not live:
            break
        if batched is not None:
            acts = batched.act_batch([runs[e].obs for e in live], [runs[e].queries[runs[e].k] for e in live], live)
        else:
            acts = [policies[e].act(runs[e].obs, runs[e].queries[runs[e].k]) for e in live]
        for e, a in zip(live, acts):
            r = runs[e]
            if before_step is not None:
                before_step(e, r.env, r.seed, r.queries[r.k], r.steps)
            if on_step is not None:
                on_step(e, r.env, r.seed, r.queries[r.k], r.obs, a)
            r.obs, _, _, truncated, info = r.env.step(a)
            r.steps += 1
            if info["sim_unstable"] or truncated:
                r.result.sim_unstable = r.result.sim_unstable or bool(info["sim_unstable"])
                finish_skill(e, False)
    if bar is not None:
        bar.close()
    for r in runs:
        r.env.close()
    return [results[s] for s in seeds]


def chained_summary(results: list[EpisodeResult], skills: list[str] | None = None) -> dict:
    """Per-skill success given the previous skill succeeded, per occurrence, and whole-task success."""
    skills = skills or [s.name.lower() for s in Skill]
    att = {s: 0 for s in skills}
    ok = {s: 0 for s in skills}
    steps = {s: [] for s in skills}
    for r in results:
        for o in r.outcomes:
            att[o.skill] += 1
            ok[o.skill] += int(o.success)
            if o.success:
                steps[o.skill].append(o.steps)
    return {
        "episodes": len(results),
        "task_success": float(np.mean([r.success for r in results])) if results else 0.0,
        "per_skill": {s: {"attempts": att[s], "successes": ok[s], "rate": ok[s] / att[s] if att[s] else None,
                          "median_steps": float(np.median(steps[s])) if steps[s] else None} for s in skills},
        "sim_unstable": int(sum(r.sim_unstable for r in results)),
    }
