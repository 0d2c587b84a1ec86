"""Evaluation of the whole hierarchy (planner + low level) on square_table or one_leg.

``qdp eval-hierarchy`` runs :class:`~qdp.agent.hierarchy.HierarchicalAgent` for N seeded
episodes in worker processes (one environment each) and writes a results JSON with the share of
episodes that assembled at least 1, 2, 3 and 4 legs, the outcomes, the per-skill success of the
executed queries (a failed skill is usually re-planned, so a skill can be attempted several
times per leg) and the episode lengths. Every finished episode is appended to
``<out>.episodes/part-<k>.jsonl`` at once: an interrupted run loses at most the episodes in
flight, and re-running the same command continues where it stopped; a folder of another
configuration is refused.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from qdp.agent.hierarchy import OUTCOMES, AgentConfig, HierarchicalAgent, build_low_level
from qdp.assembly.furniture import get_furniture
from qdp.common.files import write_json_atomic
from qdp.evaluation.harness import read_episodes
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
        workers: processes (one environment each).
        pose_refine: QDP: ``"icp"`` fits the parts' meshes to the cloud from the encoder's
            estimates (:mod:`qdp.policies.qdp.refine`); None keeps the encoder's estimates.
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

    def __post_init__(self):
        if self.furniture not in ("square_table", "one_leg"):
            raise ValueError(f"unknown furniture {self.furniture!r}; choose square_table or one_leg")
        if self.backend not in ("offline", "openai"):
            raise ValueError(f"unknown backend {self.backend!r}; choose offline or openai")
        if self.episodes < 1 or self.workers < 1:
            raise ValueError("episodes and workers must be at least 1")

        refine_config(self.pose_refine)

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
    low = build_low_level(cfg.low_level, spec, cfg.checkpoints, seed=cfg.seed, pose_refine=cfg.pose_refine)
    planner = VlmPlanner(spec, _client(cfg), config=PlannerConfig())
    _AGENT = (env, HierarchicalAgent(planner, low, AgentConfig(max_queries=cfg.max_queries, max_steps=cfg.max_steps,
                                                                   max_failures=cfg.max_failures)))


def _run_one(seed: int) -> dict:
    env, agent = _AGENT
    return agent.run_episode(env, seed).as_dict()


def summarize(cfg: HierarchyEvalConfig, episodes: list[dict]) -> dict:
    """Results of the evaluation from its episode records (any order)."""
    n = len(episodes)
    n_t = episodes[0]["n_targets"] if episodes else 0
    legs = [e["legs_assembled"] for e in episodes]
    skills = ("stabilize", "grasp", "insert", "screw")
    per_skill = {}
    for s in skills:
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


def evaluate_hierarchy(cfg: HierarchyEvalConfig, out: str | Path, progress: bool = True) -> dict:
    """Run (or resume) the evaluation and write its results JSON to ``out``."""
    out = Path(out)
    folder = out.with_name(out.stem + ".episodes")
    cfg_file = folder / "config.json"
    mine = {k: v for k, v in asdict(cfg).items() if k != "workers"}
    if cfg_file.is_file():
        theirs = json.loads(cfg_file.read_text())
        if theirs != json.loads(json.dumps(mine)):
            raise ValueError(f"{folder} holds episodes of another configuration; use another --out or delete "
                             f"that folder")
    if cfg.low_level != "expert":  # fail here, not in every worker

        build_low_level(cfg.low_level, get_furniture(cfg.furniture), cfg.checkpoints)
    folder.mkdir(parents=True, exist_ok=True)
    cfg_file.write_text(json.dumps(mine, indent=1))
    done = {e["seed"] for e in read_episodes(folder)}
    todo = [s for s in cfg.seeds() if s not in done]
    t0 = time.perf_counter()
    if todo:
        import multiprocessing as mp

        part = folder / f"part-{len(list(folder.glob('part-*.jsonl'))):03d}.jsonl"
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.episodes, initial=cfg.episodes - len(todo), desc=f"hierarchy {cfg.furniture}",
                       dynamic_ncols=True)
        w = max(1, min(cfg.workers, len(todo)))
        with open(part, "a") as f, ProcessPoolExecutor(max_workers=w, mp_context=mp.get_context("forkserver"),
                                                       initializer=_init_worker, initargs=(asdict(cfg),)) as ex:
            from concurrent.futures import as_completed

            futs = [ex.submit(_run_one, s) for s in todo]
            for fu in as_completed(futs):
                d = fu.result()
                f.write(json.dumps(d) + "\n")
                f.flush()
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(legs=d["legs_assembled"], outcome=d["outcome"])
        if bar is not None:
            bar.close()
    episodes = [e for e in read_episodes(folder) if e["seed"] in set(cfg.seeds())]
    res = summarize(cfg, episodes)
    res["wall_time_s_this_run"] = round(time.perf_counter() - t0, 1)
    write_json_atomic(out, res)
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
    n_t = max(len(r["legs_assembled_at_least"]) for r in results)
    head = ["low level (offline planner)", *[f"≥ {k} leg{'s' if k > 1 else ''}" for k in range(1, n_t + 1)],
            "stabilize", "grasp", "insert", "screw", "median steps", "outcomes"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + [":---:"] * (len(head) - 1)) + "|"]
    for r in results:
        c = r["config"]
        legs = [f"{r['legs_assembled_at_least'].get(str(k), 0.0):.2f}" for k in range(1, n_t + 1)]
        sk = []
        for s in ("stabilize", "grasp", "insert", "screw"):
            v = r["per_skill"][s]
            sk.append("—" if not v["attempts"] else f"{v['success_rate']:.2f} ({v['successes']}/{v['attempts']})")
        outc = ", ".join(f"{k} {v}" for k, v in r["outcomes"].items() if v)
        label = LOW_LEVEL_LABELS.get(c["low_level"], c["low_level"])
        if c["low_level"] == "qdp":  # older results were made before the refinement existed: without it
            label += ", refined estimates" if c.get("pose_refine") else ", encoder's estimates"
        lines.append("| " + " | ".join([label, *legs, *sk,
                                        f"{r['steps_per_episode']['median']:.0f}", outc]) + " |")
    c0 = results[0]["config"]
    lines.append("")
    lines.append(f"{c0['furniture']}, randomness {c0['randomness']}, {results[0]['episodes']} episodes (seeds "
                 f"{c0['seed']}–{c0['seed'] + c0['episodes'] - 1}); skill columns: success per executed attempt "
                 f"(successes/attempts, by the simulator's predicates).")
    return "\n".join(lines) + "\n"


__all__ = ["HierarchyEvalConfig", "evaluate_hierarchy", "markdown_table", "read_episodes", "summarize"]
