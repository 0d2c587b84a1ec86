"""The insert decoder on its own: the scripted expert (no noise) stabilizes and grasps, then QDP-A
(true states; or QDP with ``--encoder``) inserts. Separates the insert decoder's precision from the
state its own upstream skills leave. Records success and, per roll-out, the leg's horizontal offset
from the hole when the insert skill ended, and whether the leg was dropped (lying on its side).
``--release-anywhere`` turns off the runtime's rule that insert keeps the leg until it is
estimated at the hole.

    python benchmarks/insert_isolated.py --policy runs/qdp_cpu --episodes 8 --out results/lowlevel/insert_isolated.json
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="runs/qdp_cpu")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--seed", type=int, default=10001)
    ap.add_argument("--encoder", action="store_true", help="estimate the states with the policy's encoder (QDP)")
    ap.add_argument("--release-anywhere", action="store_true")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from qdp.expert.policy import ExpertPolicy, random_assembly_order, task_queries
    from qdp.assembly.predicates import skill_succeeded
    from qdp.policies.qdp.runtime import load_qdp
    from qdp.sim.env import AssemblyEnv

    env = AssemblyEnv(furniture="one_leg", randomness="med")
    spec = env.furniture
    from qdp.policies.qdp.runtime import TerminalConfig

    pol = load_qdp("one_leg", {s: f"{a.policy}/decoder_{s}" for s in ("stabilize", "grasp", "insert", "screw")},
                   f"{a.policy}/encoder" if a.encoder else None,
                   terminal=TerminalConfig(hold_until_at_hole=not a.release_anywhere))
    rows = []
    for seed in range(a.seed, a.seed + a.episodes):
        obs, _ = env.reset(seed=seed)
        qs = task_queries(spec, random_assembly_order(spec, np.random.default_rng(seed)))
        ex = ExpertPolicy(spec, seed=seed, noise=False)
        for q in qs[:2]:
            for _ in range(300):
                if ex.done(obs, q):
                    break
                obs, *_ = env.step(ex.act(obs, q))
        if not skill_succeeded(spec, obs, qs[1]):
            rows.append({"seed": seed, "expert_grasp_ok": False})
            continue
        pol.reset(seed)
        q, steps = qs[2], 0
        while steps < 150 and not pol.done(obs, q):
            obs, *_ = env.step(pol.act(obs, q))
            steps += 1
        d = obs["parts"][q.part, :2] - obs["contacts"][q.contact, :2]
        w, x, y, z = obs["parts"][q.part, 3:7]
        axis_z = 2.0 * (y * z + w * x)  # world z of the leg's long (y) axis
        rows.append({"seed": seed, "expert_grasp_ok": True, "insert_ok": bool(skill_succeeded(spec, obs, q)),
                     "steps": steps, "leg_hole_xy_mm": round(float(np.hypot(*d)) * 1000, 1),
                     "dropped": bool(abs(axis_z) < 0.5)})
    tried = [r for r in rows if r["expert_grasp_ok"]]
    res = {"command": "python benchmarks/insert_isolated.py " + " ".join(sys.argv[1:]), "policy": a.policy,
           "states": "encoder" if a.encoder else "true", "hold_until_at_hole": not a.release_anywhere,
           "inserted": sum(r["insert_ok"] for r in tried), "attempts": len(tried),
           "dropped": sum(r["dropped"] for r in tried), "episodes": rows}
    print(res["inserted"], "/", res["attempts"], "inserted;", res["dropped"], "dropped")
    if a.out:
        from qdp.common.files import write_json_atomic

        write_json_atomic(a.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
