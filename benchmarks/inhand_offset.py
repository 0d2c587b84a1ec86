"""Where the leg sits in the hand when insert starts: scripted demonstrations against roll-outs of a
learned policy, split by whether the insert then succeeded.

The offset is the held leg's position minus the end-effector's (world frame, privileged state) at
the first step of each insert. The demonstrations' spread says what the insert decoder was trained
on; the roll-outs' distance from the demonstrations' mean says how far off the learned grasp
leaves the leg. Used to diagnose insert failures on true states (QDP-A) and to check the in-hand
offset augmentation (``qdp train decoder --held-offset-std``).

    python benchmarks/inhand_offset.py --store data/square_table_med.zarr --policy-dir runs/qdp_sq \\
        --rollouts 50 --out results/lowlevel/inhand_offset_qdp_a.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def demo_offsets(store_path: str) -> np.ndarray:
    """``(N, 3)`` leg-minus-hand offsets (m) at the first step of every insert in the store."""
    from qdp.assembly.skills import Skill
    from qdp.data.store import DemoStore

    s = DemoStore(store_path)
    q, ee, parts = s.step_array("query"), s.step_array("ee_pos"), s.step_array("part_poses")
    out = []
    for k in range(s.n_episodes):
        sl = s.episode_slice(k)
        qq = q[sl]
        starts = np.flatnonzero((qq[1:, 0] == int(Skill.INSERT)) & (qq[:-1, 0] != int(Skill.INSERT))) + 1
        for i in starts:
            j = sl.start + i
            out.append(parts[j, int(qq[i, 1]), :3] - ee[j])
    if not out:
        raise ValueError(f"{store_path} holds no insert segment")
    return np.asarray(out)


def rollout_offsets(policy: str, policy_dir: str, encoder_dir: str | None, rollouts: int, seed: int, envs: int):
    """``[(insert succeeded, (3,) offset)]`` for every roll-out that reached insert."""
    from qdp.assembly.skills import Skill
    from qdp.evaluation.harness import EvalConfig, run_rollouts

    cfg = EvalConfig(policy=policy, policy_dir=policy_dir, encoder_dir=encoder_dir, rollouts=rollouts,
                     repetitions=1, seed=seed, envs=envs)
    first = {}

    def on_step(slot, env, sd, query, obs, action):
        if Skill(query.skill) == Skill.INSERT and sd not in first:
            first[sd] = np.asarray(obs["parts"][query.part][:3]) - np.asarray(obs["robot"]["ee_pos"])

    results = run_rollouts(cfg, on_step)
    rows = []
    for d in results:
        ok = [o["success"] for o in d["outcomes"] if o["skill"] == "insert"]
        if ok and d["seed"] in first:
            rows.append((bool(ok[0]), first[d["seed"]]))
    return rows


def _summary(dev_mm: np.ndarray) -> dict:
    return {"n": int(len(dev_mm)), "median_mm": round(float(np.median(dev_mm)), 2),
            "p90_mm": round(float(np.percentile(dev_mm, 90)), 2)} if len(dev_mm) else {"n": 0}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", default="data/square_table_med.zarr", help="the demonstrations the decoders learned from")
    from qdp.evaluation.harness import add_rollout_arguments

    add_rollout_arguments(ap)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    demo = demo_offsets(a.store)
    mean = demo.mean(0)
    rows = rollout_offsets(a.policy, a.policy_dir, a.encoder_dir, a.rollouts, a.seed, a.envs)

    def xy_dev(x):
        return np.linalg.norm((np.asarray(x) - mean)[:, :2], axis=1) * 1000 if len(x) else np.zeros(0)

    res = {"command": "python benchmarks/inhand_offset.py " + " ".join(sys.argv[1:]),
           "demonstrations": {"inserts": int(len(demo)), "mean_offset_mm": (mean * 1000).round(2).tolist(),
                              "std_offset_mm": (demo.std(0) * 1000).round(2).tolist(),
                              "xy_from_mean": _summary(xy_dev(demo))},
           "rollouts": {"policy": a.policy, "policy_dir": a.policy_dir, "encoder_dir": a.encoder_dir,
                        "rollouts": a.rollouts, "seed": a.seed, "reached_insert": len(rows)}}
    for ok in (True, False):
        x = [o for s, o in rows if s == ok]
        key = "insert_succeeded" if ok else "insert_failed"
        res["rollouts"][key] = {"xy_from_demo_mean": _summary(xy_dev(x)),
                                "mean_offset_mm": (np.mean(x, 0) * 1000).round(2).tolist() if x else None}
    res["wall_time_s"] = round(time.perf_counter() - t0, 1)
    text = json.dumps(res, indent=1)
    print(text)
    if a.out:
        from qdp.common.files import write_json_atomic

        write_json_atomic(a.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
