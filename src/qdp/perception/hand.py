"""The robot hand as data: its meshes in the tool-centre frame, and their canonical surface samples.

Perception does not import the simulator. The hand's visual meshes (palm and the two fingers,
closed, in the TCP-site frame) and the fingers' opening axes are read from
``$QDP_CACHE/hand/<robot>_hand.npz``, a derived file that :mod:`qdp.sim.hand_geometry` exports from
the robot description installed with the asset packages (``python -m qdp.sim.hand_geometry``;
``scripts/setup.sh`` runs it, and the ``qdp`` command makes it when it is missing). The meshes are
third-party assets, so they are read from their installed package and never committed here. The
same file serves a real rig's cloud, since the hand is the same.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from qdp.perception.meshes import CANONICAL_POINTS, cached_arrays, sample_surface

from qdp.common.cache import hand_file
COMPONENTS = ("hand", "left", "right")
_CACHE_VERSION = 2  # v1 keyed the sample by the robot description's chain.xml; v2 by the hand file


@dataclass(frozen=True)
class HandMeshes:
    """Triangle meshes of the hand in the TCP frame, fingers closed.

    Attributes: ``meshes`` ``{component: (vertices (V, 3) float64 m, faces (F, 3) int64)}`` for
    ``hand``, ``left``, ``right``; ``left_axis``, ``right_axis`` ``(3,)`` float64 opening
    directions (a finger at opening ``w`` sits ``w / 2`` along its axis); ``digest``: ten hex
    digits of the file's content; ``finger_offsets`` ``(K, 2, 3)`` float64 m or None: a linkage
    gripper's finger translations (left, right) from closed at openings ``k * opening_step`` m,
    which replace the straight axes (the fingertips of a parallelogram linkage also rise as it
    opens).
    """

    meshes: dict[str, tuple[np.ndarray, np.ndarray]]
    left_axis: np.ndarray
    right_axis: np.ndarray
    digest: str
    finger_offsets: np.ndarray | None = None
    opening_step: float = 0.0

    @classmethod
    def from_arrays(cls, z) -> "HandMeshes":
        """From the arrays of a hand file (``<c>_vertices``, ``<c>_faces``, ``<side>_axis``)."""
        missing = [k for c in COMPONENTS for k in (f"{c}_vertices", f"{c}_faces")
                   if k not in z] + [k for k in ("left_axis", "right_axis") if k not in z]
        if missing:
            raise ValueError(f"hand geometry lacks {missing}; regenerate it with python -m qdp.sim.hand_geometry")
        h = hashlib.sha1()
        for k in sorted(z.keys()):
            h.update(k.encode())
            h.update(np.ascontiguousarray(z[k]).tobytes())
        return cls(meshes={c: (np.asarray(z[f"{c}_vertices"], np.float64), np.asarray(z[f"{c}_faces"], np.int64))
                           for c in COMPONENTS},
                   left_axis=np.asarray(z["left_axis"], np.float64), right_axis=np.asarray(z["right_axis"], np.float64),
                   digest=h.hexdigest()[:10],
                   finger_offsets=np.asarray(z["finger_offsets"], np.float64) if "finger_offsets" in z else None,
                   opening_step=float(z["opening_step"]) if "opening_step" in z else 0.0)


@lru_cache(maxsize=4)
def hand_meshes(robot: str = "panda") -> HandMeshes:
    """The exported hand geometry of ``robot`` (see the module docstring)."""
    path = hand_file(robot)
    if not path.is_file():
        raise ValueError(f"no hand geometry for robot {robot!r} at {path}: export it from the robot "
                         f"description with  python -m qdp.sim.hand_geometry --robot {robot}  "
                         f"(scripts/setup.sh does this for the panda)")
    with np.load(path) as z:
        return HandMeshes.from_arrays({k: z[k] for k in z.files})


@dataclass(frozen=True)
class GripperGeometry:
    """Canonical gripper points in the tool-centre (TCP site) frame, fingers closed.

    A finger's points at opening ``width`` are ``finger + (width / 2) * axis``.
    Attributes: ``hand (M, 3)``, ``left (M, 3)``, ``right (M, 3)`` float32 m;
    ``left_axis``, ``right_axis`` ``(3,)`` unit opening directions; ``areas (3,)`` m^2 of
    hand, left, right.
    """

    hand: np.ndarray
    left: np.ndarray
    right: np.ndarray
    left_axis: np.ndarray
    right_axis: np.ndarray
    areas: np.ndarray
    finger_offsets: np.ndarray | None = None
    opening_step: float = 0.0

    def finger_offset(self, kind: str, width: float) -> np.ndarray:
        """``(3,)`` float32: where finger ``kind`` (``left``/``right``) sits at opening ``width`` m,
        relative to its closed points (``(width / 2) * axis``, or the linkage's table)."""
        s = 0 if kind == "left" else 1
        if self.finger_offsets is None:
            return (0.5 * width * (self.left_axis if s == 0 else self.right_axis)).astype(np.float32)
        T = self.finger_offsets[:, s]
        x = float(np.clip(width / self.opening_step, 0.0, len(T) - 1))
        i = min(int(x), len(T) - 2)
        f = x - i
        return (T[i] * (1.0 - f) + T[i + 1] * f).astype(np.float32)

    def finger_offsets_torch(self, kind: str, width, device=None):
        """``(B, 3)`` float32 torch: :meth:`finger_offset` for a ``(B,)`` tensor of openings."""
        w = width.float()
        s = 0 if kind == "left" else 1
        if self.finger_offsets is None:
            axis = torch.as_tensor(self.left_axis if s == 0 else self.right_axis, dtype=torch.float32, device=w.device)
            return 0.5 * w[:, None] * axis
        T = torch.as_tensor(self.finger_offsets[:, s], dtype=torch.float32, device=w.device)
        x = (w / self.opening_step).clamp(0.0, T.shape[0] - 1)
        i = x.floor().long().clamp(max=T.shape[0] - 2)
        f = (x - i)[:, None]
        return T[i] * (1.0 - f) + T[i + 1] * f


@lru_cache(maxsize=4)
def gripper_geometry(robot: str = "panda", n: int = CANONICAL_POINTS, seed: int = 0) -> GripperGeometry:
    """Area-weighted surface samples of the hand and fingers (one generator, in that order),
    cached on disk keyed by the hand file's content."""
    geo = hand_meshes(robot)
    key = f"gripper_{robot}_{n}_{seed}_{geo.digest}_v{_CACHE_VERSION}"

    def build():
        rng = np.random.default_rng(seed)
        out = {}
        for name in COMPONENTS:
            pts, area = sample_surface(*geo.meshes[name], n, rng)
            out[name] = pts.astype(np.float32)
            out[name + "_area"] = np.array(area)
        return out

    g = cached_arrays(key, build)
    return GripperGeometry(
        hand=g["hand"], left=g["left"], right=g["right"],
        left_axis=geo.left_axis / np.linalg.norm(geo.left_axis),
        right_axis=geo.right_axis / np.linalg.norm(geo.right_axis),
        areas=np.array([float(g["hand_area"]), float(g["left_area"]), float(g["right_area"])]),
        finger_offsets=geo.finger_offsets, opening_step=geo.opening_step,
    )
