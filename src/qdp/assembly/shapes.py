"""Shape variants of parts, for the paper's "v/ shape" robustness breakdown.

``twisted``: a leg whose square section turns progressively about its axis, by
``TWIST_ANGLE`` from the peg's shoulder to the top. Its render/point-sampling mesh is derived
from the FurnitureBench mesh at run time (written once to the cache folder, never committed)
and its collision body (built by :mod:`qdp.sim.scene`) is a stack of boxes turned by the local
twist. The derivation sits in ``assembly`` because the simulator renders the derived mesh and
perception samples it, and neither may import the other.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from qdp.assembly.assets import furniture_mesh_dir
from qdp.assembly.furniture import FurnitureSpec, PartKind, get_furniture
from qdp.common.cache import cache_dir
from qdp.common.files import write_text_atomic

TWIST_ANGLE = np.deg2rad(30.0)
VARIANTS = ("nominal", "twisted")


def leg_body_span(spec: FurnitureSpec) -> tuple[float, float]:
    """Leg-frame y (m) of the bottom (just above the peg's shoulder) and top of a leg's body."""
    leg = next(p for p in spec.parts if p.kind == PartKind.LEG)
    bottom = -spec.peg_end_offset + spec.thread.peg_length + 0.0005
    return bottom, leg.bbox_center[1] + leg.half_extents[1]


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


def part_mesh(furniture: FurnitureSpec | str, part: str, variant: str = "nominal") -> Path:
    """Path of the OBJ mesh of a furniture part (for a shape variant, the derived mesh)."""
    spec = get_furniture(furniture) if isinstance(furniture, str) else furniture
    p = spec.part(part)
    if variant != "nominal" and p.kind != PartKind.LEG:
        raise ValueError(f"shape variants apply to legs; {part!r} is a {p.kind.value}")
    y0, y1 = leg_body_span(spec)
    return Path(variant_mesh(spec.mesh_dir, p.mesh, variant, y0, y1))
