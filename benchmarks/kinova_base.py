"""Where the Kinova Gen3 stands: reach, joint-limit margin and manipulability over the workspace.

    python benchmarks/kinova_base.py --out results/kinova/base_placement.json

For each candidate base position (along the world x axis; the Panda stands at the origin)
the tool, pointing down, is solved by damped least squares (from the home posture, joint
limits enforced, the null space pulled to home) onto a grid over FurnitureBench's workspace
(``qdp.assembly.cell.WORKSPACE_X/Y``, the corner fixture's corner included) at three heights
(a leg's grasp, a screw above the tabletop, the safe height) and four tool yaws 90 degrees
apart (the screw's wrist turns sweep the yaw; joint 7 is continuous, but a yaw far from home
can still take joints 1-6 to their limits). Reported per candidate: targets reached (1 mm,
0.5 degree), the least joint-limit margin of joints 2, 4 and 6 over them, and the least
manipulability ``sqrt(det(J J^T))`` (a singularity drives it to zero). Kinematics only.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from qdp.assembly.cell import WORKSPACE_X, WORKSPACE_Y, FixtureSpec  # noqa: E402
from qdp.assembly.transforms import rot_z  # noqa: E402
from qdp.common.files import write_json_atomic  # noqa: E402
from qdp.sim.core import AssemblySim, SimConfig  # noqa: E402

R_DOWN = np.diag([1.0, -1.0, -1.0])


def solve(sim: AssemblySim, pos: np.ndarray, R: np.ndarray, iters: int = 400):
    """Joint angles putting the tool at ``pos``, ``R`` (or the closest the limits allow); the
    position and rotation errors (m, rad) and the manipulability there."""
    m, d = sim.model, sim.data
    ids = sim.arm_joint_ids
    lo = np.where(m.jnt_limited[ids], m.jnt_range[ids, 0], -np.inf)
    hi = np.where(m.jnt_limited[ids], m.jnt_range[ids, 1], np.inf)
    home = sim.robot.home_qpos
    q = home.copy()
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(iters):
        d.qpos[sim.arm_qpos] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        p, Rc = d.site_xpos[sim.tcp_site], d.site_xmat[sim.tcp_site].reshape(3, 3)
        Re = R @ Rc.T
        e = np.concatenate([pos - p, 0.5 * np.array([Re[2, 1] - Re[1, 2], Re[0, 2] - Re[2, 0], Re[1, 0] - Re[0, 1]])])
        mujoco.mj_jacSite(m, d, jp, jr, sim.tcp_site)
        J = np.vstack([jp, jr])[:, sim.arm_dofs]
        Jp = J.T @ np.linalg.inv(J @ J.T + 1e-6 * np.eye(6))
        dq = Jp @ e + 0.1 * (np.eye(len(q)) - Jp @ J) @ (home - q)
        n = np.linalg.norm(dq)
        q = np.clip(q + dq * min(1.0, 0.1 / n if n > 0 else 1.0), lo + 1e-3, hi - 1e-3)
        if np.linalg.norm(e[:3]) < 1e-5 and np.linalg.norm(e[3:]) < 1e-5:
            break
    margin = np.min(np.minimum(q - lo, hi - q)[np.isfinite(lo)])
    return q, float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:])), float(np.sqrt(np.linalg.det(J @ J.T))), float(margin)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robot", default="kinova_gen3")
    ap.add_argument("--offsets", default="-0.05,0.0,0.05,0.10,0.15", help="base x positions to compare, m")
    ap.add_argument("--out", default="results/kinova/base_placement.json")
    args = ap.parse_args()
    sim = AssemblySim(SimConfig(furniture="one_leg", robot=args.robot))
    root = sim.model.body(sim.robot.root_body).id
    fx, fy = FixtureSpec().corner
    xs = list(np.linspace(WORKSPACE_X[0], WORKSPACE_X[1], 4)) + [fx - 0.05]
    ys = list(np.linspace(WORKSPACE_Y[0], WORKSPACE_Y[1], 5)) + [fy - 0.05]
    heights = (0.04, 0.09, 0.22)  # m: a leg's grasp point, a screw above the tabletop, safe_z
    yaws = np.deg2rad([0.0, 90.0, 180.0, -90.0])
    targets = [(x, y, z, a) for x, y in zip(xs * len(ys), np.repeat(ys, len(xs))) for z in heights for a in yaws]
    t0 = time.perf_counter()
    rows = {}
    for off in (float(v) for v in args.offsets.split(",")):
        sim.model.body_pos[root] = [off, 0.0, 0.0]
        reached, margins, manip, worst = 0, [], [], None
        for x, y, z, a in targets:
            _, ep, er, w, mg = solve(sim, np.array([x, y, z]), rot_z(a) @ R_DOWN)
            ok = ep < 1e-3 and er < np.deg2rad(0.5)
            reached += ok
            if ok:
                margins.append(mg)
                manip.append(w)
            elif worst is None:
                worst = [round(float(v), 3) for v in (x, y, z, np.rad2deg(a))]
        rows[f"{off:+.2f}"] = {
            "base_x_m": off, "targets": len(targets), "reached": int(reached),
            "least_joint_margin_rad": round(min(margins), 3) if margins else None,
            "least_manipulability": round(min(manip), 4) if manip else None,
            "median_manipulability": round(float(np.median(manip)), 4) if manip else None,
            "first_unreached_x_y_z_yawdeg": worst,
        }
        print(f"base x {off:+.2f}: {rows[f'{off:+.2f}']}")
    result = {"benchmark": "kinova_base", "robot": args.robot,
              "command": f"python benchmarks/kinova_base.py --robot {args.robot} --offsets {args.offsets} --out {args.out}",
              "workspace": {"x": [round(float(v), 4) for v in xs], "y": [round(float(v), 4) for v in ys],
                            "z": list(heights), "yaw_deg": [0, 90, 180, -90]},
              "candidates": rows, "wall_time_s": round(time.perf_counter() - t0, 1)}
    write_json_atomic(args.out, result)
    print(json.dumps({k: v for k, v in result.items() if k != "candidates"}))


if __name__ == "__main__":
    main()
