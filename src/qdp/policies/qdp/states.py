"""The queried states ``s_i``, ``s_j``, ``s_e`` as feature vectors (numpy, batched over leading axes).

Rotation of the queried part, two forms:

* ``"rotinv"`` (default, the paper's rotation-invariant form) — two numbers per part. Both
  FurnitureBench parts are symmetric about their own *y* axis (a leg's long axis; the tabletop's
  thickness axis, which points up out of the face with the holes), and a cloud without normals
  cannot see a turn about it (the square leg and the tabletop look the same every quarter turn).
  So rotation about that axis is dropped:

  - **leg**: the two angles of the *swing* that tilts the world vertical onto the leg's axis,
    i.e. the rotation vector of that minimal rotation, whose third (vertical) component is zero:
    ``(rx, ry)`` in radians about world *x* and *y*. ``(0, 0)`` is a leg standing upright; the
    form is continuous everywhere except for a leg exactly upside down. The leg's twist about its
    axis is what screwing changes and what the paper's invariance deliberately ignores: progress
    is read from the leg's height instead.
  - **tabletop**: it lies flat in the table plane (tilt is always ~0 and carries no information),
    so its in-plane heading ``psi`` is what remains; folded by the four-fold symmetry it is
    given as ``(cos 4 psi, sin 4 psi)``, continuous across the quarter-turn wrap.

* ``"quat"`` (the w/o rot-inv ablation) — the full unit quaternion ``(w, x, y, z)`` with
  ``w >= 0`` (the sign fixed, since ``q`` and ``-q`` are the same rotation).

``s_j`` is the contact point's position (3,); a query with no contact (stabilize, grasp) gets
zeros and a mask. ``s_e`` is the end-effector position (3,), its 6-D rotation (first two
columns, 6,) and the gripper opening (1,), m: 10 numbers.
"""

from __future__ import annotations

import numpy as np

from qdp.assembly.furniture import FurnitureSpec, PartKind
from qdp.assembly.transforms import quat_to_mat

ROT_DIMS = {"rotinv": 2, "quat": 4}
EE_DIM = 10


def rot_dim(mode: str) -> int:
    try:
        return ROT_DIMS[mode]
    except KeyError:
        raise ValueError(f"unknown rotation form {mode!r}; choose one of {sorted(ROT_DIMS)}") from None


def leg_swing(R: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` -> ``(..., 2)``: rotation vector (rad) of the swing from world up to the part's *y* axis."""
    a = R[..., :, 1]
    c = np.clip(a[..., 2], -1.0, 1.0)
    theta = np.arccos(c)
    s = np.sqrt(np.maximum(a[..., 0] ** 2 + a[..., 1] ** 2, 0.0))
    k = np.where(s > 1e-9, theta / np.maximum(s, 1e-12), 1.0)
    return np.stack([-a[..., 1] * k, a[..., 0] * k], axis=-1)


def swing_axis(r: np.ndarray) -> np.ndarray:
    """Inverse of :func:`leg_swing` for the axis: ``(2,)`` swing rotation vector ``(rx, ry)`` ->
    the leg's unit axis ``(3,)`` in the world (Rodrigues' formula applied to world up)."""
    v = np.array([r[0], r[1], 0.0])
    th = np.linalg.norm(v)
    z = np.array([0.0, 0.0, 1.0])
    if th < 1e-12:
        return z
    k = v / th
    return z * np.cos(th) + np.cross(k, z) * np.sin(th) + k * np.dot(k, z) * (1 - np.cos(th))


def folded_heading(R: np.ndarray, symmetry: np.ndarray | int) -> np.ndarray:
    """``(..., 3, 3)`` -> ``(..., 2)``: ``(cos n psi, sin n psi)`` of the heading ``psi`` of the
    part's *x* axis in the world plane, ``n`` the order of its symmetry."""
    psi = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    n = np.asarray(symmetry, dtype=np.float64)
    return np.stack([np.cos(n * psi), np.sin(n * psi)], axis=-1)


def canonical_quat(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def part_rotation(spec: FurnitureSpec, part: np.ndarray, quat: np.ndarray, mode: str = "rotinv") -> np.ndarray:
    """Rotation features of part ids ``part (...,)`` with orientations ``quat (..., 4)`` -> ``(..., rot_dim)``."""
    rot_dim(mode)
    quat = np.asarray(quat, dtype=np.float64)
    if mode == "quat":
        return canonical_quat(quat)
    part = np.asarray(part)
    R = quat_to_mat(quat)
    out = np.empty(quat.shape[:-1] + (2,))
    is_top = np.array([p.kind == PartKind.TABLETOP for p in spec.parts])[part]
    sym = np.array([p.symmetry for p in spec.parts])[part]
    out[...] = leg_swing(R)
    if np.any(is_top):
        out[is_top] = folded_heading(R[is_top], sym[is_top])
    return out


def ee_state(ee_pos: np.ndarray, ee_quat: np.ndarray, gripper_width: np.ndarray) -> np.ndarray:
    """``(..., 3)``, ``(..., 4)``, ``(..., 1)`` -> ``s_e (..., 10)``."""
    R = quat_to_mat(np.asarray(ee_quat, dtype=np.float64))
    r6 = np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)
    return np.concatenate([np.asarray(ee_pos, dtype=np.float64), r6,
                           np.asarray(gripper_width, dtype=np.float64).reshape(r6.shape[:-1] + (1,))], axis=-1)


def queried_targets(spec: FurnitureSpec, query: np.ndarray, part_poses: np.ndarray, contact_poses: np.ndarray,
                    mode: str = "rotinv") -> dict[str, np.ndarray]:
    """Ground-truth ``s_i``, ``s_j`` of queries.

    Args:
        query: ``(..., 3)`` int ``[skill, part, contact]`` (contact ``-1`` for none).
        part_poses: ``(..., P, 7)`` positions (m) and wxyz quaternions of all parts.
        contact_poses: ``(..., C, 7)`` of all contact points.

    Returns ``{"part_pos" (..., 3), "part_rot" (..., rot_dim), "contact_pos" (..., 3),
    "contact_mask" (...,) float}``.
    """
    query = np.asarray(query)
    part = query[..., 1].astype(np.int64)
    contact = query[..., 2].astype(np.int64)
    pp = np.take_along_axis(np.asarray(part_poses), part[..., None, None], axis=-2)[..., 0, :]
    has = contact >= 0
    cp = np.take_along_axis(np.asarray(contact_poses), np.maximum(contact, 0)[..., None, None], axis=-2)[..., 0, :]
    return {
        "part_pos": pp[..., :3],
        "part_rot": part_rotation(spec, part, pp[..., 3:], mode),
        "contact_pos": np.where(has[..., None], cp[..., :3], 0.0),
        "contact_mask": has.astype(np.float64),
    }


def condition_vector(part_pos, part_rot, contact_pos, ee) -> np.ndarray:
    """Concatenate ``[s_i, s_j, s_e]`` along the last axis: ``(..., 3 + rot_dim + 3 + 10)``."""
    return np.concatenate([part_pos, part_rot, contact_pos, ee], axis=-1)


def clip_gripper_width(obs: dict) -> dict:
    """The simulated fingers can close a fraction of a millimetre past zero: clip the opening."""
    w = float(np.asarray(obs["robot"]["gripper_width"]).reshape(-1)[0])
    if w >= 0:
        return obs
    return {**obs, "robot": {**obs["robot"], "gripper_width": np.array([0.0])}}
