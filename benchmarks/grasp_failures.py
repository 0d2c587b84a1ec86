"""How learned grasps fail: the state of the queried leg and the hand when each grasp ends.

Rolls a policy out on one_leg (as ``qdp eval`` does) and, from the privileged state of the last
step of every grasp, sorts the grasp into: ``lifted`` (succeeded), ``knocked_over`` (the leg's
long axis more than 45 degrees off vertical), ``lifted_off_grasp_point`` (the leg is up and in the
fingers, but the hand holds it outside the predicate's area around the grasp point: more than
15 mm along the leg or 12 mm off its axis, or with one finger), ``held_not_lifted`` (fingers
closed on the leg, which stays within 5 cm of where it stood), ``closed_on_nothing`` (fingers shut, hand away
from the leg), ``never_closed`` (gripper still open), and ``other``. Used to decide what the
grasp decoder needs next.

    python benchmarks/grasp_failures.py --policy-dir runs/qdp_sq --rollouts 50 \\
        --out results/lowlevel/grasp_failures_qdp_a.json
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time

import numpy as np


def classify(leg0: np.ndarray, leg: np.ndarray, ee: np.ndarray, width: float, success: bool) -> str:
    """``leg0`` / ``leg`` (7,) poses (position, wxyz) at the grasp's start and end, ``ee`` (3,)."""
    from qdp.assembly.transforms import quat_to_mat

    if success:
        return "lifted"
    axis = quat_to_mat(leg[3:7])[:, 1]  # a leg's long axis is its own y axis
    if np.degrees(np.arccos(min(1.0, abs(float(axis[2]))))) > 45.0:
        return "knocked_over"
    near = np.hypot(*(ee[:2] - leg[:2])) < 0.02
    if width >= 0.07:
        return "never_closed"
    if near and 0.01 <= width and leg[2] - leg0[2] >= 0.05:
        return "lifted_off_grasp_point"
    if near and width >= 0.01 and np.linalg.norm(leg[:3] - leg0[:3]) < 0.05:
        return "held_not_lifted"
    if width < 0.01 and not near:
        return "closed_on_nothing"
    return "other"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    from qdp.evaluation.harness import add_rollout_arguments

    add_rollout_arguments(ap)
    a = ap.parse_args()
    import torch

    from qdp.assembly.skills import Skill
    from qdp.evaluation.harness import EvalConfig, run_rollouts

    torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    cfg = EvalConfig(policy=a.policy, policy_dir=a.policy_dir, encoder_dir=a.encoder_dir, rollouts=a.rollouts,
                     repetitions=1, seed=a.seed, envs=a.envs)
    first, last = {}, {}

    def on_step(slot, env, sd, query, obs, action):
        if Skill(query.skill) == Skill.GRASP:
            rec = (np.array(obs["parts"][query.part], dtype=float), np.array(obs["robot"]["ee_pos"], dtype=float),
                   float(np.asarray(obs["robot"]["gripper_width"]).reshape(-1)[0]))
            first.setdefault(sd, rec)
            last[sd] = rec

    results = run_rollouts(cfg, on_step)
    from qdp.assembly.predicates import SkillTolerances
    from qdp.assembly.transforms import make_pose, pose_inv, quat_to_mat

    tol = SkillTolerances()
    counts, steps, offsets = collections.Counter(), collections.defaultdict(list), collections.defaultdict(list)
    for d in results:
        g = [o for o in d["outcomes"] if o["skill"] == "grasp"]
        if not g or d["seed"] not in last:
            continue
        kind = classify(first[d["seed"]][0], *last[d["seed"]], bool(g[0]["success"]))
        counts[kind] += 1
        steps[kind].append(g[0]["steps"])
        leg, ee, _ = last[d["seed"]]
        tcp = (pose_inv(make_pose(leg[:3], quat_to_mat(leg[3:7]))) @ np.append(ee, 1.0))[:3] - np.asarray(tol.grasp_point)
        offsets[kind].append((abs(tcp[1]), float(np.hypot(tcp[0], tcp[2]))))
    res = {"command": "python benchmarks/grasp_failures.py " + " ".join(sys.argv[1:]),
           "policy": a.policy, "policy_dir": a.policy_dir, "encoder_dir": a.encoder_dir, "rollouts": a.rollouts,
           "seed": a.seed, "grasps": int(sum(counts.values())), "counts": dict(counts.most_common()),
           "median_steps": {k: float(np.median(v)) for k, v in steps.items()},
           "median_hand_from_grasp_point_mm": {
               k: {"axial": round(float(np.median([x[0] for x in v])) * 1000, 1),
                   "radial": round(float(np.median([x[1] for x in v])) * 1000, 1)} for k, v in offsets.items()},
           "wall_time_s": round(time.perf_counter() - t0, 1)}
    print(json.dumps(res, indent=1))
    if a.out:
        from qdp.common.files import write_json_atomic

        write_json_atomic(a.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
