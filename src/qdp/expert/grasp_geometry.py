"""Where the fingers can close on a leg: the footprint they sweep, the room left by the other parts.

Used by the grasp skill to choose its tool yaw and by the assembly-order generator
(:func:`qdp.expert.policy.order_executable`) to put a crowded leg later.
"""

from __future__ import annotations

import numpy as np

from qdp.assembly.furniture import FurnitureSpec
from qdp.assembly.transforms import yaw_of
from qdp.expert.config import ExpertConfig
from qdp.expert.machine import pose_of

PAD_BELOW_TCP = 0.050  # m, lowest point of the Panda's finger pads below the tool centre (its spec's pad_below_tcp)
# Footprint swept by each finger as it closes (m), measured on the Panda's finger collision
# geometry: from the open finger's outer face (66 mm from the tool centre along the closing
# direction) in to where its pads meet the part, and 20 mm either side across (the Panda's spec's
# finger_sweep; another robot's comes from its spec through ExpertConfig.finger_sweep).
FINGER_OUTER, FINGER_HALF_ACROSS = 0.066, 0.020
# Tool yaws tried around each face-aligned one: a square leg closed on up to 30 degrees off its
# faces turns into the pads (it stands on a low-friction table), so a crowded leg can still be
# taken between its neighbours instead of knocking one over.
YAW_OFFSETS = np.deg2rad(np.arange(-30.0, 31.0, 5.0))
CLEARANCE_WANTED = 0.004  # m of room between the closing fingers and any other part


def part_footprints(spec: FurnitureSpec, parts: np.ndarray, skip: set[int], above_z: float) -> list[np.ndarray]:
    """``(K, 2)`` xy points covering the footprint of every part not in ``skip`` that reaches
    above height ``above_z`` (its bounding box's faces, sampled and projected).

    Args:
        parts: ``(P, 7)`` part poses (position, quaternion wxyz), m.
    """
    g = np.linspace(-1.0, 1.0, 5)
    a, b = (x.ravel() for x in np.meshgrid(g, g))
    out = []
    for i, row in enumerate(parts):
        if i in skip:
            continue
        p = spec.parts[i]
        h, c = np.asarray(p.half_extents), np.asarray(p.bbox_center)
        faces = []
        for ax in range(3):
            o1, o2 = [k for k in range(3) if k != ax]
            for sgn in (-1.0, 1.0):
                pts = np.zeros((a.size, 3))
                pts[:, ax] = sgn * h[ax]
                pts[:, o1], pts[:, o2] = a * h[o1], b * h[o2]
                faces.append(pts + c)
        T = pose_of(row)
        world = np.concatenate(faces) @ T[:3, :3].T + T[:3, 3]
        if world[:, 2].max() > above_z:
            out.append(world[:, :2])
    return out


def finger_room(footprints: list[np.ndarray], centre: np.ndarray, yaw: float, inner: float,
                sweep: tuple[float, float] = (FINGER_OUTER, FINGER_HALF_ACROSS)) -> float:
    """Smallest gap (m, negative when overlapping) between the area the two fingers sweep as
    they close on a part of half-width ``inner`` at ``centre`` (xy) with tool yaw ``yaw``, and
    the ``footprints``; ``sweep``: the open fingers' outer reach along the closing direction and
    half width across it (the robot's :attr:`~qdp.sim.robots.RobotSpec.finger_sweep`)."""
    outer, across = sweep
    u = np.array([-np.sin(yaw), np.cos(yaw)])  # closing axis
    v = np.array([np.cos(yaw), np.sin(yaw)])
    half = np.array([(outer - inner) / 2, across])
    mid = (outer + inner) / 2
    gap = np.inf
    for pts in footprints:
        for sgn in (-1.0, 1.0):
            rel = pts - (centre[:2] + sgn * mid * u)
            local = np.abs(np.stack([rel @ u, rel @ v], axis=1)) - half
            outside = np.linalg.norm(np.maximum(local, 0.0), axis=1)
            inside = np.minimum(local.max(axis=1), 0.0)  # depth of points inside the sweep
            gap = min(gap, float(np.min(outside + inside)))
    return gap


def grasp_options(spec: FurnitureSpec, parts: np.ndarray, part: int,
                  skip: set[int] | None = None, pad_below: float = PAD_BELOW_TCP,
                  sweep: tuple[float, float] = (FINGER_OUTER, FINGER_HALF_ACROSS)) -> list[tuple[float, float, float]]:
    """Every candidate top-down grasp of leg ``part``: ``(room m, offset rad, tool yaw rad)``
    for the four face-aligned yaws and :data:`YAW_OFFSETS` around each; parts in ``skip``
    (besides ``part`` itself) are treated as absent; ``pad_below``: the robot's pads reach this far
    below the tool centre (:attr:`qdp.sim.robots.RobotSpec.pad_below_tcp`)."""
    T = pose_of(parts[part])
    grasp_z = (T @ np.array([0.0, ExpertConfig.grasp_above, 0.0, 1.0]))[2]
    footprints = part_footprints(spec, parts, {part} | (skip or set()), grasp_z - pad_below)
    inner = spec.parts[part].half_extents[0]
    leg_yaw = yaw_of(T[:3, :3])
    return [(finger_room(footprints, T[:3, 3], leg_yaw + k * np.pi / 2 + off, inner, sweep), float(off),
             float(leg_yaw + k * np.pi / 2 + off))
            for k in range(4) for off in YAW_OFFSETS]


def grasp_room(spec: FurnitureSpec, parts: np.ndarray, part: int, skip: set[int] | None = None,
               pad_below: float = PAD_BELOW_TCP, sweep: tuple[float, float] = (FINGER_OUTER, FINGER_HALF_ACROSS)) -> float:
    """The most room (m) any candidate grasp of ``part`` leaves (:func:`grasp_options`)."""
    return max(o[0] for o in grasp_options(spec, parts, part, skip, pad_below, sweep))
