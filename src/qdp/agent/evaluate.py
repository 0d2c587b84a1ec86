"""Evaluation of the whole hierarchy (planner + low level) on square_table or one_leg.

``qdp eval-hierarchy`` runs :class:`~qdp.agent.hierarchy.HierarchicalAgent` for N seeded
episodes in worker processes (one environment each) and writes a results JSON with the share of
episodes that assembled at least 1, 2, 3 and 4 legs, the outcomes, the per-skill success of the
executed queries (a failed skill is usually re-planned, so a skill can be attempted several
times per leg) and the episode lengths. Every finished episode is appended to the episode log
``<out>.episodes/`` (:mod:`qdp.evaluation.episode_log`, the same as ``qdp eval``'s) at once: an
interrupted run loses at most the episodes in flight, and re-running the same command continues
where it stopped; a log of another configuration, simulator or model weights is refused.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from qdp.agent.hierarchy import OUTCOMES
from qdp.common.procs import check_ray_address, executor
from qdp.evaluation.deployable import check_cloud, observer_factory
from qdp.evaluation.episode_log import EpisodeLog, append_record, log_folder, write_results
from qdp.evaluation.harness import legacy_ignore
from qdp.rollout.runner import SKILL_NAMES
from qdp.agent.hierarchy import AgentConfig, HierarchicalAgent, low_level_choice, planner_scene
from qdp.evaluation.policies import build_policy, model_folders
from qdp.evaluation.provenance import provenance
from qdp.evaluation.reports import sim_version_marks
from qdp.planner.loop import PlannerConfig, VlmPlanner
from qdp.planner.openai_client import OpenAIClient
from qdp.planner.rules import RuleBasedPlanner
from qdp.policies.qdp.refine import refine_config
from qdp.sim.env import AssemblyEnv


@dataclass
class HierarchyEvalConfig:
    """One evaluation of the hierarchy.

    Attributes:
        furniture: ``square_table`` or ``one_leg``.
        low_level: ``qdp``, ``qdp-a``, ``bc``, ``dp3`` or ``expert``.
        checkpoints: model folder of the low level (None for the expert).
        backend: planner backend: ``offline`` (the rule-based reasoner), or ``openai`` with
            ``model`` / ``base_url`` (OpenAI-compatible server; the key from ``$OPENAI_API_KEY``).
        episodes, seed: episodes ``seed, seed+1, ...``.
        max_queries, max_steps, max_failures: per-episode budgets (:class:`~qdp.agent.hierarchy.AgentConfig`).
        workers: processes (one environment each); on Ray, actors.
        ray: run the episodes on a Ray cluster at this address (``auto``, ``HOST:PORT``,
            ``local:N``; :func:`qdp.common.procs.parse_ray_address`) instead of local processes;
            execution only, like ``workers``.
        pose_refine: QDP: ``"icp"`` fits the parts' meshes to the cloud from the encoder's
            estimates (:mod:`qdp.policies.qdp.refine`); None keeps the encoder's estimates.
        cloud: where the low level's cloud comes from (:mod:`qdp.evaluation.deployable`):
            ``synthetic`` (the paper's protocol) or ``rendered`` (the four depth cameras through
            the rig pipeline; the low level sees only the rig observation).
    """

    furniture: str = "square_table"
    randomness: str = "med"
    low_level: str = "qdp"
    checkpoints: str | None = "checkpoints/qdp_cpu_square_table"
    backend: str = "offline"
    model: str | None = None
    base_url: str | None = None
    episodes: int = 50
    seed: int = 20000
    max_queries: int = 30
    max_steps: int = 5000
    max_failures: int = 4
    workers: int = 2
    pose_refine: str | None = "icp"
    cloud: str = "synthetic"
    ray: str | None = None

    def __post_init__(self):
        check_ray_address(self.ray)
        if self.furniture not in ("square_table", "one_leg"):
            raise ValueError(f"unknown furniture {self.furniture!r}; choose square_table or one_leg")
        if self.backend not in ("offline", "openai"):
            raise ValueError(f"unknown backend {self.backend!r}; choose offline or openai")
        if self.episodes < 1 or self.workers < 1:
            raise ValueError("episodes and workers must be at least 1")

        refine_config(self.pose_refine)
        check_cloud(self.cloud)
        if self.cloud == "rendered" and self.low_level != "qdp":
            raise ValueError(f"low level {self.low_level}: the hierarchy's deployable path (cloud='rendered') "
                             "estimates the planner's scene with QDP's encoder; use low_level='qdp' or "
                             "cloud='synthetic'")

    def policy_choice(self):
        """The low level for :func:`qdp.evaluation.policies.policy_factory`."""
        return low_level_choice(self.low_level, self.checkpoints, seed=self.seed, pose_refine=self.pose_refine,
                                cloud=self.cloud)

    def seeds(self) -> list[int]:
        return [self.seed + k for k in range(self.episodes)]


def _client(cfg: HierarchyEvalConfig):

    if cfg.backend == "openai":
        return OpenAIClient(model=cfg.model, base_url=cfg.base_url)
    return RuleBasedPlanner()


_AGENT = None


def _init_worker(cfg_d: dict) -> None:
    import torch

    torch.set_num_threads(1)
    global _AGENT

    cfg = HierarchyEvalConfig(**cfg_d)
    env = AssemblyEnv(furniture=cfg.furniture, randomness=cfg.randomness, max_episode_steps=10**7)
    spec = env.furniture
    low = build_policy(cfg.policy_choice(), spec)
    planner = VlmPlanner(spec, _client(cfg), config=PlannerConfig(), scene=planner_scene(cfg.cloud, low))
    _AGENT = (env, HierarchicalAgent(planner, low, AgentConfig(max_queries=cfg.max_queries, max_steps=cfg.max_steps,
                                                                   max_failures=cfg.max_failures),
                                     make_observer=observer_factory(cfg.cloud)))


def _run_one(seed: int) -> dict:
    env, agent = _AGENT
    return agent.run_episode(env, seed).as_dict()


def summarize(cfg: HierarchyEvalConfig, episodes: list[dict]) -> dict:
    """Results of the evaluation from its episode records (any order)."""
    n = len(episodes)
    n_t = episodes[0]["n_targets"] if episodes else 0
    legs = [e["legs_assembled"] for e in episodes]
    per_skill = {}
    for s in SKILL_NAMES:
        a = sum(e["per_skill"][s]["attempts"] for e in episodes)
        k = sum(e["per_skill"][s]["successes"] for e in episodes)
        per_skill[s] = {"attempts": a, "successes": k, "success_rate": round(k / a, 4) if a else None}
    steps = [e["steps"] for e in episodes]
    return {
        "schema": "qdp-eval-hierarchy", "schema_version": 1, "config": asdict(cfg), "episodes": n,
        "legs_assembled_at_least": {str(k): round(sum(x >= k for x in legs) / max(n, 1), 4) for k in range(1, n_t + 1)},
        "legs_assembled_histogram": {str(k): sum(x == k for x in legs) for k in range(n_t + 1)},
        "task_success": round(sum(bool(e["success"]) for e in episodes) / max(n, 1), 4),
        "outcomes": {o: sum(e["outcome"] == o for e in episodes) for o in OUTCOMES},
        "per_skill": per_skill,
        "queries_per_episode": {"median": float(np.median([len(e["queries"]) for e in episodes])) if n else None},
        "steps_per_episode": {"median": float(np.median(steps)) if n else None,
                              "mean": round(float(np.mean(steps)), 1) if n else None},
        "wall_time_s_per_episode": {"median": float(np.median([e["wall_time_s"] for e in episodes])) if n else None},
        "per_episode": [{"seed": e["seed"], "outcome": e["outcome"], "legs": e["legs_assembled"],
                         "queries": [q["name"] + ("" if q["success"] else " (failed)") for q in e["queries"]]}
                        for e in sorted(episodes, key=lambda e: e["seed"])],
    }


LOG_LEGACY = {"cloud": "synthetic"}
"""Fields older logs lack, with the value they were run with (every log before the setting was synthetic)."""

LOG_IGNORE = ("workers", "ray", "checkpoints")
"""Configuration fields that do not make a log foreign: execution (workers, ray) and the model
folder's path (the models' checksums in the provenance decide, wherever the folder lies)."""


def evaluate_hierarchy(cfg: HierarchyEvalConfig, out: str | Path, progress: bool = True) -> dict:
    """Run (or resume) the evaluation and write its results JSON to ``out``."""

    out = Path(out)
    prov = provenance(model_folders(cfg.policy_choice()))  # a missing model fails here, not in every worker
    log = EpisodeLog.open(log_folder(out), "qdp-eval-hierarchy", asdict(cfg), prov,
                          ignore=LOG_IGNORE + legacy_ignore(log_folder(out), cfg, LOG_LEGACY))
    done = {e["seed"] for e in log.records()}
    todo = [s for s in cfg.seeds() if s not in done]
    t0 = time.perf_counter()
    if todo:
        (part,) = log.new_parts(1)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.episodes, initial=cfg.episodes - len(todo), desc=f"hierarchy {cfg.furniture}",
                       dynamic_ncols=True)
        w = max(1, min(cfg.workers, len(todo)))
        with executor(w, _init_worker, (asdict(cfg),),
                      what=f"{log_folder(out)} keeps the recorded episodes; run the same command again "
                           "to resume", ray=cfg.ray) as (ex, stop):
            from concurrent.futures import as_completed

            futs = [ex.submit(_run_one, s) for s in todo]
            for fu in as_completed(futs):
                d = fu.result()
                with stop.commit():
                    append_record(part, d)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(legs=d["legs_assembled"], outcome=d["outcome"])
        if bar is not None:
            bar.close()
    want = set(cfg.seeds())
    episodes: dict = {}
    for e in log.records():
        if e["seed"] in want:
            episodes.setdefault(e["seed"], e)
    res = summarize(cfg, list(episodes.values()))
    res["provenance"] = prov
    res["wall_time_s_this_run"] = round(time.perf_counter() - t0, 1)
    write_results(out, res)
    return res


LOW_LEVEL_LABELS = {"qdp": "QDP (encoder + decoders)", "qdp-a": "QDP-A (true states)", "bc": "BC", "dp3": "DP3",
                    "expert": "scripted expert"}


def markdown_table(results: list[dict]) -> str:
    """One row per results dict of :func:`evaluate_hierarchy`: legs assembled (share of episodes
    with at least k legs), per-attempt skill success, median steps and outcomes."""
    if not results:
        raise ValueError("no hierarchy results to tabulate")
    for r in results:
        if r.get("schema") != "qdp-eval-hierarchy":
            raise ValueError(f"not a qdp eval-hierarchy results file (schema {r.get('schema')!r})")

    marks, sim_note = sim_version_marks(results)
    n_t = max(len(r["legs_assembled_at_least"]) for r in results)
    head = ["low level (offline planner)", *[f"≥ {k} leg{'s' if k > 1 else ''}" for k in range(1, n_t + 1)],
            *SKILL_NAMES, "median steps", "outcomes"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + [":---:"] * (len(head) - 1)) + "|"]
    for r, mark in zip(results, marks):
        c = r["config"]
        legs = [f"{r['legs_assembled_at_least'].get(str(k), 0.0):.2f}" for k in range(1, n_t + 1)]
        sk = []
        for s in SKILL_NAMES:
            v = r["per_skill"][s]
            sk.append("—" if not v["attempts"] else f"{v['success_rate']:.2f} ({v['successes']}/{v['attempts']})")
        outc = ", ".join(f"{k} {v}" for k, v in r["outcomes"].items() if v)
        label = LOW_LEVEL_LABELS.get(c["low_level"], c["low_level"])
        if c["low_level"] == "qdp":  # older results were made before the refinement existed: without it
            label += ", refined estimates" if c.get("pose_refine") else ", encoder's estimates"
        label += mark
        lines.append("| " + " | ".join([label, *legs, *sk,
                                        f"{r['steps_per_episode']['median']:.0f}", outc]) + " |")
    c0 = results[0]["config"]
    lines.append("")
    lines.append(f"{c0['furniture']}, randomness {c0['randomness']}, {results[0]['episodes']} episodes (seeds "
                 f"{c0['seed']}–{c0['seed'] + c0['episodes'] - 1}); skill columns: success per executed attempt "
                 f"(successes/attempts, by the simulator's predicates).")
    if sim_note:
        lines += ["", sim_note]
    return "\n".join(lines) + "\n"


__all__ = ["HierarchyEvalConfig", "evaluate_hierarchy", "markdown_table", "summarize"]
