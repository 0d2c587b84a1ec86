"""Wall time, throughput and size of collecting the paper's demonstration set.

    python benchmarks/collection.py --episodes 300 --workers 2 --out results/collection_square_table_med.json

Collects ``--episodes`` square_table demonstrations at medium randomness into a temporary store
(deleted afterwards unless ``--keep``), and in the same run measures the bare simulator on one
core (``env.step`` with a fixed target, no expert, no recording) for comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402


def bare_steps_per_s(n: int = 300) -> float:
    from qdp.sim.env import AssemblyEnv
    from qdp.assembly.transforms import rot6d_action

    env = AssemblyEnv(furniture="square_table", randomness="med")
    env.reset(seed=0)
    a = rot6d_action([0.45, 0.0, 0.25], np.diag([1.0, -1.0, -1.0]), -1.0)
    for _ in range(10):
        env.step(a)
    t = time.perf_counter()
    for _ in range(n):
        env.step(a)
    return n / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--randomness", default="med")
    ap.add_argument("--out", required=True)
    ap.add_argument("--keep", default=None, help="keep the store at this path instead of deleting it")
    args = ap.parse_args()

    from qdp.data.collect import CollectConfig, collect
    from qdp.common.files import write_json_atomic

    tmp = tempfile.mkdtemp(prefix="qdp-collect-")
    path = args.keep or os.path.join(tmp, "square_table.zarr")
    try:
        summary = collect(CollectConfig(furniture="square_table", randomness=args.randomness,
                                        episodes=args.episodes, workers=args.workers), path, progress=True)
        bare = bare_steps_per_s()
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    result = {
        "benchmark": "collection",
        "command": f"python benchmarks/collection.py --episodes {args.episodes} --workers {args.workers} --out {args.out}",
        "furniture": "square_table", "randomness": args.randomness, **summary,
        "store_megabytes": round(summary["store_bytes"] / 2**20, 1),
        "bare_simulator_steps_per_s_one_core": round(bare, 1),
        "collection_over_bare_per_worker": round(summary["steps_per_s_per_worker"] / bare, 3),
    }
    result.pop("store", None)
    write_json_atomic(args.out, result)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
