"""Rigid-body math on plain numpy arrays, shared by every layer.

Conventions used throughout qdp:

* positions are metres, angles radians;
* quaternions are scalar-first ``(w, x, y, z)`` (MuJoCo's order), unit norm;
* a pose is a 4x4 homogeneous matrix ``T`` (``T[:3, :3]`` rotation, ``T[:3, 3]`` position)
  or a ``(pos (3,), quat (4,))`` pair;
* the continuous 6-D rotation representation (Zhou et al. 2019) is the first two *columns*
  of the rotation matrix, concatenated: ``r6 = [R[:, 0], R[:, 1]]`` of shape ``(6,)``.

Functions accept a single item; the few that say so also accept a leading batch dimension.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(..., 4)``; raises on a zero-norm input."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < _EPS):
        raise ValueError("quaternion has zero norm; expected a unit quaternion (w, x, y, z)")
    return q / n


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of ``(..., 4)`` quaternions (w, x, y, z)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(..., 3, 3)`` from quaternion ``(..., 4)`` (w, x, y, z)."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) with ``w >= 0`` from a rotation matrix ``(3, 3)``."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    if q[0] < 0:
        q = -q
    return q / np.linalg.norm(q)


def axis_angle_to_quat(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / max(np.linalg.norm(axis), _EPS)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def make_pose(pos: np.ndarray, rot: np.ndarray | None = None) -> np.ndarray:
    """4x4 pose from a position ``(3,)`` and a rotation (``(3, 3)`` matrix or ``(4,)`` quat)."""
    T = np.eye(4)
    T[:3, 3] = np.asarray(pos, dtype=np.float64)
    if rot is not None:
        rot = np.asarray(rot, dtype=np.float64)
        T[:3, :3] = quat_to_mat(rot) if rot.shape == (4,) else rot
    return T


def pose_inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a ``(..., 4, 4)`` rigid transform."""
    T = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def rot6d_from_mat(R: np.ndarray) -> np.ndarray:
    """``(..., 6)`` continuous rotation representation: the first two columns of ``R``."""
    R = np.asarray(R, dtype=np.float64)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def mat_from_rot6d(r6: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(..., 3, 3)`` from a 6-D representation by Gram-Schmidt.

    Raises ``ValueError`` when the two vectors are (nearly) zero or parallel, since no
    rotation is defined then.
    """
    r6 = np.asarray(r6, dtype=np.float64)
    a, b = r6[..., :3], r6[..., 3:6]
    na = np.linalg.norm(a, axis=-1, keepdims=True)
    if np.any(na < 1e-6):
        raise ValueError("6-D rotation: first column has zero norm")
    x = a / na
    b = b - np.sum(x * b, axis=-1, keepdims=True) * x
    nb = np.linalg.norm(b, axis=-1, keepdims=True)
    if np.any(nb < 1e-6):
        raise ValueError("6-D rotation: the two columns are parallel; no rotation is defined")
    y = b / nb
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)


def yaw_of(R: np.ndarray) -> float:
    """Heading (rad) of the rotation's x axis projected onto the world xy plane."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


def wrap_angle(a: np.ndarray | float, period: float = 2 * np.pi) -> np.ndarray | float:
    """Wrap ``a`` into ``[-period/2, period/2)``."""
    return (np.asarray(a) + period / 2) % period - period / 2


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad) of the rotation ``R`` (geodesic distance to the identity)."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def rot6d_action(pos, R, grip: float) -> np.ndarray:
    """Build an absolute ``(10,)`` action from a position, a rotation matrix and a grip."""
    return np.concatenate([np.asarray(pos, dtype=np.float64), rot6d_from_mat(R), [float(grip)]])
