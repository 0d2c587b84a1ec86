"""The high-level planner evaluation (paper Sec. V-B, Fig. 6) -> results/highlevel_<backend>.json + .png

    python benchmarks/highlevel.py --episodes 20 --out results/highlevel_offline.json

Every planner variant (qdp, w/o VLM-PC, w/o marks, w/o history, n = 0..5) on the same seeded
square_table episodes, nominal and perturbed; skills executed by the scripted expert with
restore-and-retry, memoised on the executed query sequence (see qdp.planner.benchmark).
``--backend openai --base-url ... --model ...`` runs the same experiment against a real VLM.
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")


def main() -> int:
    import argparse

    from qdp.cli.plan import register

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="command")
    register(sub)
    args = ap.parse_args(["eval-planner"] + sys.argv[1:])
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
