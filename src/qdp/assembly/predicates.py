"""Success predicates of the four skills and the assembled check, in one place.

Every consumer -- the scripted expert, the learned policies' terminal checks, evaluation and
the planner -- judges progress with these functions, on a :class:`SceneState` that a
simulator (or a real-world state estimator) fills in. Nothing here knows about MuJoCo.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from qdp.assembly.furniture import FurnitureSpec
from qdp.assembly.skills import Query, Skill
from qdp.assembly.transforms import make_pose, pose_inv, rot_y, wrap_angle, yaw_of


@dataclass
class SceneState:
    """What the predicates look at.

    Attributes:
        part_poses: ``(P, 4, 4)`` world poses of the parts, in ``FurnitureSpec.parts`` order.
        ee_pose: ``(4, 4)`` world pose of the tool centre point (between the finger pads).
        gripper_width: distance between the fingers, m.
        finger_contact: ``(P, 2)`` bool, whether the left / right finger touches part ``p``.
        engaged: ``(C,)`` int, id of the part whose thread is engaged in contact ``j``, or -1.
        stabilize_target: ``(4, 4)`` world pose of the tabletop pushed into the fixture corner.
        table_height: world z of the work-table surface, m.
    """

    part_poses: np.ndarray
    ee_pose: np.ndarray
    gripper_width: float
    finger_contact: np.ndarray
    engaged: np.ndarray
    stabilize_target: np.ndarray
    table_height: float = 0.0


def scene_state_from_obs(obs: dict) -> SceneState:
    """The predicates' view of an environment observation (its privileged entries)."""
    parts = np.asarray(obs["parts"])
    target = np.asarray(obs["stabilize_target"])
    return SceneState(
        part_poses=np.array([make_pose(p[:3], p[3:7]) for p in parts]),
        ee_pose=make_pose(obs["robot"]["ee_pos"], obs["robot"]["ee_quat"]),
        gripper_width=float(np.asarray(obs["robot"]["gripper_width"]).ravel()[0]),
        finger_contact=np.asarray(obs["finger_contact"]).astype(bool),
        engaged=np.asarray(obs["engaged"]),
        stabilize_target=make_pose(target[:3], target[3:7]),
    )


@dataclass(frozen=True)
class SkillTolerances:
    """Thresholds of the skill predicates (metres, radians).

    Attributes:
        stabilize_pos: largest xy distance of the tabletop from its corner pose.
        stabilize_yaw: largest yaw error (modulo the tabletop's 90-degree symmetry).
        stabilize_tilt: largest tilt of the tabletop's hole axis from vertical.
        grasp_lift: height the grasped part's lowest point must be above the table.
        grasp_axial: largest distance of the tool centre from the leg's grasp point along
            the leg's axis (the "small controlled area").
        grasp_radial: largest distance of the tool centre from the leg's axis.
        grasp_point: the leg-frame point (m) the tool centre should be at when grasping:
            15 mm above the leg's frame origin, the middle of its body.
    """

    stabilize_pos: float = 0.010
    stabilize_yaw: float = np.deg2rad(5.0)
    stabilize_tilt: float = np.deg2rad(5.0)
    grasp_lift: float = 0.010
    grasp_axial: float = 0.015
    grasp_radial: float = 0.012
    grasp_point: tuple[float, float, float] = field(default=(0.0, 0.015, 0.0))


def _symmetric_rotations(order: int) -> list[np.ndarray]:
    return [rot_y(2 * np.pi * k / order) for k in range(max(order, 1))]


def relative_pose(T_base: np.ndarray, T_part: np.ndarray) -> np.ndarray:
    """``inv(T_base) @ T_part``: the part's pose in the base part's frame."""
    return pose_inv(T_base) @ T_part


def within_assembly_tolerance(
    spec: FurnitureSpec, rel: np.ndarray, target: np.ndarray, symmetry: int = 1
) -> bool:
    """FurnitureBench's check of a relative pose ``rel`` against an assembled ``target``.

    Each component of the position difference is within ``spec.tolerance.pos`` and each
    column of the rotation has cosine similarity at least ``spec.tolerance.cos`` with the
    target's. A part with ``symmetry`` k about its own *y* axis is also accepted at the k
    rotations that leave it unchanged (a square leg seated a quarter turn on is assembled).
    """
    tol = spec.tolerance
    if np.any(np.abs(rel[:3, 3] - target[:3, 3]) > np.asarray(tol.pos)):
        return False
    return _alignment(rel[:3, :3], target[:3, :3], symmetry) >= tol.cos


def _alignment(R: np.ndarray, target: np.ndarray, symmetry: int) -> float:
    """Over the ``symmetry`` rotations that leave the part unchanged, the best smallest
    column cosine between ``R`` and ``target`` (1 when aligned exactly)."""
    return max(float(np.min(np.sum((R @ S) * target, axis=0)))  # column-wise dot products
               for S in _symmetric_rotations(symmetry))


def is_assembled(spec: FurnitureSpec, state: SceneState, part: int, contact: int) -> bool:
    """Whether part ``part`` sits assembled in contact ``contact`` (geometry only)."""
    base = spec.part_id(spec.base)
    rel = relative_pose(state.part_poses[base], state.part_poses[part])
    target = spec.assembled_rel_pose(spec.parts[part].name, spec.contacts[contact].name)
    return within_assembly_tolerance(spec, rel, target, spec.parts[part].symmetry)


def seated_alignment(spec: FurnitureSpec, state: SceneState, part: int, contact: int) -> float:
    """Smallest column cosine between the part's rotation relative to the base and its
    assembled one, over the part's symmetric rotations (1 when aligned exactly)."""
    base = spec.part_id(spec.base)
    rel = relative_pose(state.part_poses[base], state.part_poses[part])
    target = spec.assembled_rel_pose(spec.parts[part].name, spec.contacts[contact].name)
    return _alignment(rel[:3, :3], target[:3, :3], spec.parts[part].symmetry)


def assembled_pairs(spec: FurnitureSpec, state: SceneState) -> dict[int, int]:
    """``{part id: contact id}`` of every attachable part that is assembled somewhere."""
    out: dict[int, int] = {}
    for name in spec.attachable:
        i = spec.part_id(name)
        for j in range(spec.n_contacts):
            if is_assembled(spec, state, i, j):
                out[i] = j
                break
    return out


def task_success(spec: FurnitureSpec, state: SceneState) -> bool:
    """Every target part of the furniture is assembled (into distinct holes)."""
    pairs = assembled_pairs(spec, state)
    targets = [spec.part_id(n) for n in spec.targets]
    holes = [pairs[i] for i in targets if i in pairs]
    return len(holes) == len(targets) and len(set(holes)) == len(holes)


def stabilized(spec: FurnitureSpec, state: SceneState, tol: SkillTolerances = SkillTolerances()) -> bool:
    """The tabletop lies flat, pushed into the fixture corner (position and yaw)."""
    T = state.part_poses[spec.part_id(spec.base)]
    tgt = state.stabilize_target
    if np.linalg.norm(T[:2, 3] - tgt[:2, 3]) > tol.stabilize_pos:
        return False
    if np.arccos(np.clip(T[2, 1], -1, 1)) > tol.stabilize_tilt:  # hole axis (y) vs world z
        return False
    sym = 2 * np.pi / spec.parts[spec.part_id(spec.base)].symmetry
    return abs(float(wrap_angle(yaw_of(T[:3, :3]) - yaw_of(tgt[:3, :3]), sym))) <= tol.stabilize_yaw


def grasped(spec: FurnitureSpec, state: SceneState, part: int, tol: SkillTolerances = SkillTolerances()) -> bool:
    """Both fingers hold ``part``, it is lifted off the table, and the grasp is in the part's
    controlled area (the tool centre near the grasp point, on the part's axis)."""
    if not bool(np.all(state.finger_contact[part])):
        return False
    T = state.part_poses[part]
    lowest = _lowest_point(spec, part, T)
    if lowest < state.table_height + tol.grasp_lift:
        return False
    tcp_local = pose_inv(T) @ np.append(state.ee_pose[:3, 3], 1.0)
    d = tcp_local[:3] - np.asarray(tol.grasp_point)
    return abs(d[1]) <= tol.grasp_axial and np.hypot(d[0], d[2]) <= tol.grasp_radial


def inserted(state: SceneState, part: int, contact: int) -> bool:
    """The part's thread has caught in the intended hole."""
    return int(state.engaged[contact]) == part


def screwed(spec: FurnitureSpec, state: SceneState, part: int, contact: int) -> bool:
    """The part is assembled in the intended hole (engaged and within tolerance)."""
    return inserted(state, part, contact) and is_assembled(spec, state, part, contact)


def _lowest_point(spec: FurnitureSpec, part: int, T: np.ndarray) -> float:
    """World z of the lowest corner of the part's bounding box."""
    p = spec.parts[part]
    hx, hy, hz = p.half_extents
    cx, cy, cz = p.bbox_center
    corners = np.array(
        [[cx + sx * hx, cy + sy * hy, cz + sz * hz, 1.0]
         for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    )
    return float((corners @ T.T)[:, 2].min())


def skill_succeeded(spec: FurnitureSpec, obs: dict, query: Query) -> bool:
    """The shared success predicate of a query's skill, judged on the observation."""
    st = scene_state_from_obs(obs)
    if query.skill == Skill.STABILIZE:
        return stabilized(spec, st)
    if query.skill == Skill.GRASP:
        return grasped(spec, st, query.part)
    if query.skill == Skill.INSERT:
        return inserted(st, query.part, query.contact)
    return screwed(spec, st, query.part, query.contact)
