"""What an evaluation does to a scene besides running the policy: clear the planner's view, knock
a leg out of its hole, push the tabletop.

They drive the simulator directly (gripper-only motions, state surgery), so they live here, above
``sim``, for the hierarchy and the planner benchmark to share.
"""

from __future__ import annotations

import numpy as np
from qdp.assembly.transforms import quat_to_mat, rot6d_action
from qdp.sim.core import resting_pose


def _hold(env, obs: dict, steps: int) -> dict:

    a = rot6d_action(obs["robot"]["ee_pos"], quat_to_mat(obs["robot"]["ee_quat"]), -1.0)
    for _ in range(steps):
        obs, *_ = env.step(a)
    return obs


def clear_view(env, obs: dict, steps: int = 15, lateral: bool = False) -> dict:
    """Move the empty hand out of the camera's way before the planner looks: open the gripper
    in place (5 control steps), then go straight up to 0.30 m keeping the orientation, then,
    with ``lateral``, over the robot's base side to ``(0.35, 0.0, 0.30)``. ``steps`` control
    steps per leg of the motion. Not used while a leg is held (the grasp skill lifts it)."""

    R = quat_to_mat(obs["robot"]["ee_quat"])
    p0 = np.asarray(obs["robot"]["ee_pos"], dtype=float)
    for _ in range(5):
        obs, *_ = env.step(rot6d_action(p0, R, -1.0))
    legs = [np.array([p0[0], p0[1], max(p0[2], 0.30)])]
    if lateral:
        legs.append(np.array([0.35, 0.0, 0.30]))
    start = p0
    for goal in legs:
        for k in range(1, steps + 1):
            obs, *_ = env.step(rot6d_action(start + (goal - start) * k / steps, R, -1.0))
        start = goal
    return obs


def knock_leg_out(env, leg: int, x: float, y: float, yaw: float, obs: dict, settle: int = 10) -> dict:
    """Perturbation: take ``leg`` out of its hole (thread disengaged) and stand it on the table
    at ``(x, y)`` (m, world) with ``yaw`` (rad). Returns the observation after settling."""
    import mujoco

    u = env.unwrapped
    sim, spec = u.sim, u.furniture
    table = sim.threads.as_array().reshape(-1, 8)
    js = np.nonzero(table[:, 0].round() == leg)[0]
    if len(js) == 0:
        raise ValueError(f"part {leg} is not engaged in any hole; nothing to knock out")
    j = int(js[0])
    table[j] = 0.0
    table[j, 0] = -1
    sim.threads.load_array(sim.data, table.ravel())
    h = sim.threads.holes[j]
    s = spec.thread.engage_height
    sim.data.qpos[h.slide_qpos] = s
    sim.data.qpos[h.turn_qpos] = s / sim.threads.k
    sim.move_part(leg, resting_pose(spec, leg, x, y, yaw))
    d = sim.part_dofs[leg]
    sim.data.qvel[d:d + 6] = 0.0
    mujoco.mj_forward(sim.model, sim.data)
    return _hold(env, obs, settle)


def push_tabletop(env, obs: dict, velocity=(-0.35, 0.0, 0.0), settle: int = 15) -> dict:
    """Perturbation: kick the tabletop (engaged legs follow) and let it come to rest."""
    env.unwrapped.push_part(env.unwrapped.furniture.base, linear_velocity=velocity)
    return _hold(env, obs, settle)
