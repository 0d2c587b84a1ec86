"""The point-cloud contract shared by every source (synthetic, rendered, real rig).

Label convention (identical to the camera segmentation of :mod:`qdp.sim.cameras`):
``0`` table / background (work table, fixture), ``1 + i`` part ``i`` of
``FurnitureSpec.parts``, ``1 + P`` the robot (gripper), and ``UNKNOWN_LABEL`` (``-1``) for
points whose origin is not known (a real camera without segmentation).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

UNKNOWN_LABEL = -1
BACKGROUND_LABEL = 0


def robot_label(n_parts: int) -> int:
    """Label of robot points in a scene with ``n_parts`` furniture parts (``1 + P``)."""
    return 1 + int(n_parts)


@dataclass
class PointCloud:
    """A scene cloud in the world frame.

    Attributes:
        points: ``(N, 3)`` float32, world frame, metres.
        labels: ``(N,)`` int16 (module docstring for the convention).
    """

    points: np.ndarray
    labels: np.ndarray

    def __post_init__(self):
        self.points = np.asarray(self.points, dtype=np.float32)
        self.labels = np.asarray(self.labels, dtype=np.int16)
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {self.points.shape}")
        if self.labels.shape != (self.points.shape[0],):
            raise ValueError(
                f"labels must have shape ({self.points.shape[0]},) to match the points, got {self.labels.shape}"
            )

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def select(self, mask_or_index) -> PointCloud:
        """A new cloud of the points picked by a boolean mask ``(N,)`` or an index array."""
        return PointCloud(self.points[mask_or_index], self.labels[mask_or_index])

    def save(self, path) -> None:
        """Write ``points`` and ``labels`` to an ``.npz`` file."""
        np.savez_compressed(path, points=self.points, labels=self.labels)

    @classmethod
    def load(cls, path) -> PointCloud:
        """Read an ``.npz`` with ``points (N, 3)`` and optionally ``labels (N,)`` (else unknown)."""
        with np.load(path) as z:
            if "points" not in z:
                raise ValueError(f"{path}: no 'points' array (found {sorted(z.files)}); expected points (N, 3)")
            pts = z["points"]
            labels = z["labels"] if "labels" in z else np.full(len(pts), UNKNOWN_LABEL, np.int16)
        return cls(pts, labels)


@runtime_checkable
class CloudSource(Protocol):
    """Anything that turns an environment observation into a scene cloud.

    ``obs`` is the observation dict of :class:`qdp.sim.env.AssemblyEnv`: ``parts (P, 7)``
    (position, wxyz quaternion), ``robot["ee_pos"] (3,)``, ``robot["ee_quat"] (4,)`` and
    ``robot["gripper_width"] (1,)``.
    """

    def cloud(self, obs: dict) -> PointCloud: ...
