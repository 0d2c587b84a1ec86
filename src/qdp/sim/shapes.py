"""Shape variants of parts, for the paper's "v/ shape" robustness breakdown.

``twisted``: a leg whose square section turns progressively about its axis, by
``TWIST_ANGLE`` from the peg's shoulder to the top. Its render/point-sampling mesh is derived
from the FurnitureBench mesh at run time (written once to the cache folder, never committed)
and its collision body is a stack of boxes turned by the local twist.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from qdp.common.files import write_text_atomic
from qdp.sim.assets import furniture_mesh_dir

TWIST_ANGLE = np.deg2rad(30.0)
VARIANTS = ("nominal", "twisted")


def cache_dir() -> Path:
    """Folder for derived assets: ``$QDP_CACHE`` or ``~/.cache/qdp``."""
    d = Path(os.environ.get("QDP_CACHE", Path.home() / ".cache" / "qdp"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def twist_fraction(y: np.ndarray, y0: float, y1: float) -> np.ndarray:
    """Fraction ``(0..1)`` of the full twist at leg-frame height ``y`` (m)."""
    return np.clip((np.asarray(y) - y0) / (y1 - y0), 0.0, 1.0)


def write_twisted_obj(src: Path, dst: Path, y0: float, y1: float, angle: float = TWIST_ANGLE) -> Path:
    """Write ``src`` OBJ twisted about its y axis (``angle`` rad between ``y0`` and ``y1``).

    Normals and texture coordinates are dropped (MuJoCo recomputes normals). The file is
    written to a temporary name and renamed, so a crash never leaves a partial mesh.
    """
    out_lines = []
    for line in src.read_text().splitlines():
        if line.startswith("v "):
            x, y, z = (float(t) for t in line.split()[1:4])
            a = angle * float(twist_fraction(y, y0, y1))
            c, s = np.cos(a), np.sin(a)
            out_lines.append(f"v {c * x + s * z:.7f} {y:.7f} {-s * x + c * z:.7f}")
        elif line.startswith("f "):
            out_lines.append("f " + " ".join(t.split("/")[0] for t in line.split()[1:]))
    return write_text_atomic(dst, "\n".join(out_lines) + "\n")


def variant_mesh(furniture_mesh_folder: str, mesh: str, variant: str, y0: float, y1: float) -> Path:
    """Path of the mesh of ``variant`` (the package's own file for ``nominal``)."""
    src = furniture_mesh_dir(furniture_mesh_folder) / mesh
    if variant == "nominal":
        return src
    if variant != "twisted":
        raise ValueError(f"unknown shape variant {variant!r}; choose one of {VARIANTS}")
    dst = cache_dir() / "meshes" / f"{Path(mesh).stem}_twisted{int(round(np.rad2deg(TWIST_ANGLE)))}.obj"
    if not dst.is_file():
        write_twisted_obj(src, dst, y0, y1)
    return dst
