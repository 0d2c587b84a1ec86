"""Quality of the scripted expert: per-skill success and steps per skill over seeded episodes.

    python benchmarks/expert_quality.py --furniture square_table --randomness med --episodes 100 \\
        --workers 2 --out results/expert_quality_square_table_med.json
    python benchmarks/expert_quality.py --robot kinova_gen3 --furniture one_leg --randomness med \\
        --episodes 100 --out results/kinova/expert_quality_one_leg_med.json

Each episode: reset with the seed, draw a random executable order with the same seed, run
stabilize then grasp / insert / screw per leg (chained: a skill runs only after the previous
one succeeded), judged by the shared predicates. Per-skill success is the fraction of attempts
of that skill that succeeded (the paper's conditional, chained success).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from multiprocessing import get_context

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402


def run_one(args: tuple[str, str, int, str]) -> dict:
    furniture, randomness, seed, robot = args
    from qdp.rollout.runner import run_task
    from qdp.expert.policy import ExpertPolicy, random_assembly_order, task_queries
    from qdp.sim.env import AssemblyEnv

    global _ENV
    key = (furniture, randomness, robot)
    if _ENV.get("key") != key:
        _ENV = {"key": key, "env": AssemblyEnv(furniture=furniture, randomness=randomness, robot=robot)}
    env = _ENV["env"]
    obs, _ = env.reset(seed=seed)
    order = random_assembly_order(env.furniture, np.random.default_rng(seed), parts=obs["parts"])
    policy = ExpertPolicy(env.furniture, seed=seed, robot=robot)
    res, _ = run_task(env, policy, task_queries(env.furniture, order), seed=seed, order=order, obs=obs)
    return res.as_dict()


_ENV: dict = {}


def summarize(episodes: list[dict]) -> dict:
    skills: dict[str, dict[str, list]] = {}
    for ep in episodes:
        for o in ep["outcomes"]:
            s = skills.setdefault(o["skill"], {"success": [], "steps": []})
            s["success"].append(o["success"])
            s["steps"].append(o["steps"])
    out = {}
    for name in ("stabilize", "grasp", "insert", "screw"):
        if name not in skills:
            continue
        s = skills[name]
        steps = np.array(s["steps"])
        ok = np.array(s["success"])
        out[name] = {
            "attempts": int(len(ok)),
            "success_rate": round(float(ok.mean()), 4),
            "steps_median": float(np.median(steps)),
            "steps_p10_p90": [float(np.percentile(steps, 10)), float(np.percentile(steps, 90))],
            "steps_max": int(steps.max()),
            "steps_of_successes_median": float(np.median(steps[ok])) if ok.any() else None,
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--furniture", default="square_table", choices=["square_table", "one_leg"])
    ap.add_argument("--randomness", default="med", choices=["low", "med", "high"])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="first seed; episodes use seed, seed+1, ...")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--robot", default="panda", help="robot registry name (panda, kinova_gen3)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()

    jobs = [(args.furniture, args.randomness, args.seed + k, args.robot) for k in range(args.episodes)]
    t0 = time.perf_counter()
    if args.workers > 1:
        with get_context("forkserver").Pool(args.workers) as pool:
            episodes = pool.map(run_one, jobs, chunksize=1)
    else:
        episodes = [run_one(j) for j in jobs]
    wall = time.perf_counter() - t0
    n_legs = [sum(o["skill"] == "screw" and o["success"] for o in ep["outcomes"]) for ep in episodes]
    result = {
        "benchmark": "expert_quality",
        "command": (f"python benchmarks/expert_quality.py --furniture {args.furniture} --randomness {args.randomness} "
                    f"--episodes {args.episodes} --seed {args.seed} --workers {args.workers}"
                    + (f" --robot {args.robot}" if args.robot != "panda" else "") + f" --out {args.out}"),
        "robot": args.robot,
        "furniture": args.furniture,
        "randomness": args.randomness,
        "episodes": args.episodes,
        "task_success_rate": round(float(np.mean([ep["success"] for ep in episodes])), 4),
        "legs_assembled_histogram": {str(k): int(sum(n == k for n in n_legs)) for k in range(5)},
        "sim_unstable_episodes": int(sum(ep["sim_unstable"] for ep in episodes)),
        "per_skill": summarize(episodes),
        "episode_steps_median": float(np.median([ep["steps"] for ep in episodes])),
        "wall_time_s": round(wall, 1),
        "workers": args.workers,
        "failed_seeds": [ep["seed"] for ep in episodes if not ep["success"]],
    }
    from qdp.common.files import write_json_atomic

    write_json_atomic(args.out, result)
    print(json.dumps({k: v for k, v in result.items() if k != "failed_seeds"}, indent=2))


if __name__ == "__main__":
    main()
