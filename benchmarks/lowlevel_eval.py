"""Closed-loop success of QDP's low level on a task: QDP-A (decoders on true states) and QDP
(decoders on the encoder's estimates from synthetic scene clouds).

Each roll-out: reset with its seed at the given randomness, a random executable order, the task's
queries executed by the low level skill by skill (terminal checks + time-outs), each skill judged
by the shared predicate; a failed skill ends the roll-out, so per-skill rates are chained
(success given the previous skill succeeded), as in the paper's Table 1.

    python benchmarks/lowlevel_eval.py --policy runs/qdp_cpu --furniture one_leg --episodes 50 \
        --out results/lowlevel_one_leg_med.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

SKILLS = ["stabilize", "grasp", "insert", "screw"]


def run_mode(args) -> dict:
    mode, policy, furniture, randomness, seeds, n_envs, cloud = args
    import torch

    torch.set_num_threads(1)
    from qdp.evaluation.lockstep import chained_summary, run_lockstep
    from qdp.policies.qdp.runtime import load_qdp
    from qdp.sim.env import AssemblyEnv

    dec = {s: str(Path(policy) / f"decoder_{s}") for s in SKILLS}
    enc = None if mode == "qdp-a" else str(Path(policy) / "encoder")

    def make_policy(k):
        return load_qdp(furniture, dec, enc, n_envs=k, seed=seeds[0])

    t0 = time.perf_counter()
    res = run_lockstep(lambda: AssemblyEnv(furniture=furniture, randomness=randomness), make_policy, seeds,
                       n_envs=n_envs, progress=False)
    out = chained_summary(res, SKILLS)
    out["wall_time_s"] = round(time.perf_counter() - t0, 1)
    out["failed_seeds"] = [r.seed for r in res if not r.success]
    out["episodes_detail"] = [r.as_dict() for r in res]
    return {"mode": mode, **out}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="runs/qdp_cpu", help="policy folder (encoder/, decoder_<skill>/)")
    ap.add_argument("--furniture", default="one_leg")
    ap.add_argument("--randomness", default="med")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=10_000, help="first seed (disjoint from the training seeds)")
    ap.add_argument("--envs", type=int, default=5, help="environments stepped in lockstep per process")
    ap.add_argument("--modes", default="qdp-a,qdp")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    seeds = list(range(a.seed, a.seed + a.episodes))
    modes = a.modes.split(",")
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=min(a.workers, len(modes))) as ex:
        rows = list(ex.map(run_mode, [(m, a.policy, a.furniture, a.randomness, seeds, a.envs, "synthetic") for m in modes]))
    cfg = {}
    meta_path = Path(a.policy) / "encoder" / "model" / "meta.json"
    if meta_path.is_file():
        cfg["encoder_step"] = json.loads(meta_path.read_text()).get("step")
    result = {
        "command": "python benchmarks/lowlevel_eval.py " + " ".join(sys.argv[1:]),
        "furniture": a.furniture, "randomness": a.randomness, "episodes": a.episodes, "seeds": [seeds[0], seeds[-1]],
        "policy": a.policy, "per_skill_is": "chained: success given the previous skill succeeded",
        "wall_time_s": round(time.perf_counter() - t0, 1), "cpu_count": os.cpu_count(), **cfg,
        "rows": rows,
    }
    for r in rows:
        rates = {s: r["per_skill"][s]["rate"] for s in SKILLS}
        print(r["mode"], {k: (None if v is None else round(v, 3)) for k, v in rates.items()}, "task", r["task_success"])
    if a.out:
        from qdp.evaluation.video import write_json_atomic

        write_json_atomic(a.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
