"""Part meshes and their surface samples: OBJ loading (trimesh), area-weighted sampling, a disk cache.

**Loading** goes through :func:`trimesh.load` (no processing, so no vertex merging or face
re-ordering). trimesh splits an OBJ's vertices wherever normals or texture coordinates differ
and emits its ``o`` sections last-first; :func:`load_mesh` puts the sections back in the
file's order, so the triangles (``vertices[faces]``) are the file's triangles in the file's
order — which is what the sampled points depend on.

**Sampling** (:func:`sample_surface`) is qdp's own area-weighted sampler rather than
:func:`trimesh.sample.sample_surface`, for a measured reason: the canonical clouds it draws are
what the shipped encoders were trained on, and trimesh's sampler, while drawing from the same
distribution, consumes the random stream differently (one ``random(n)`` scaled by the total
area and a ``searchsorted`` on the cumulative areas, then ``(n, 2)`` barycentric draws folded by
subtracting one) — on the square-table tabletop and leg4 meshes with the same seed, none of
its 32768 points coincides with any point of the shipped sample (measured with trimesh 5.2.5).
The sampler here is ``Generator.choice`` over the triangle areas, then two ``random(n)`` draws
reflected into the triangle (``u, v -> 1 - u, 1 - v``).

**Cache**: samples are stored as ``.npz`` under ``$QDP_CACHE/pointcloud`` (default
``~/.cache/qdp``), keyed by what determines them, written atomically, rebuilt when unreadable.
"""

from __future__ import annotations

import hashlib
import io
import warnings
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np
import trimesh

from qdp.assembly.shapes import part_mesh
from qdp.common.cache import cache_dir
from qdp.common.files import write_bytes_atomic

CANONICAL_POINTS = 32768
"""Points of every component's canonical sample (a cloud takes a random window of it)."""
_CACHE_VERSION = 1


# ----------------------------------------------------------------------------- loading
def load_mesh(path: str | Path) -> trimesh.Trimesh:
    """The triangle mesh of an OBJ file, its triangles in the file's order (metres as stored).

    Texture coordinates, normals and materials are ignored. Polygons are triangulated by
    trimesh (the shipped meshes are all triangles). Raises ``ValueError`` for a file without
    faces.
    """
    path = Path(path)
    with warnings.catch_warnings():  # trimesh's texture bookkeeping warns on faces without UVs
        warnings.filterwarnings("ignore", category=RuntimeWarning, module=r"trimesh\.visual")
        scene = trimesh.load(path, file_type="obj", process=False, maintain_order=True,
                             group_material=False, skip_materials=True, force="scene")
    # trimesh pops the file's sections from the end: reversed, they are in file order
    parts = [g for g in reversed(list(scene.geometry.values())) if len(getattr(g, "faces", ())) > 0]
    if not parts:
        raise ValueError(f"{path}: no vertices or faces; expected a triangle mesh in OBJ format")
    offsets = np.cumsum([0] + [len(g.vertices) for g in parts[:-1]])
    V = np.concatenate([np.asarray(g.vertices, dtype=np.float64) for g in parts])
    F = np.concatenate([np.asarray(g.faces, dtype=np.int64) + o for g, o in zip(parts, offsets)])
    return trimesh.Trimesh(vertices=V, faces=F, process=False)


def load_obj(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(V, 3)`` float64 and triangles ``(F, 3)`` int64 of an OBJ file (:func:`load_mesh`)."""
    m = load_mesh(path)
    return np.asarray(m.vertices), np.asarray(m.faces)


# ----------------------------------------------------------------------------- sampling
def triangle_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """``(F,)`` areas of the triangles (unit of ``V`` squared)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_surface(V: np.ndarray, F: np.ndarray, n: int, rng: np.random.Generator,
                   normals: bool = False):
    """``n`` i.i.d. points uniform on the mesh surface (area-weighted); returns them and the area
    (and, with ``normals``, the unit normals ``(n, 3)`` of their triangles, in between).

    ``V (V, 3)``, ``F (F, 3)`` as :func:`load_obj` (or a trimesh's ``vertices``, ``faces``).
    The random stream is consumed exactly as the shipped canonical clouds were drawn (see the
    module docstring for why this is not :func:`trimesh.sample.sample_surface`).
    """
    areas = triangle_areas(V, F)
    total = float(areas.sum())
    if not total > 0:
        raise ValueError("mesh has zero surface area; cannot sample points on it")
    tri = rng.choice(len(F), size=n, p=areas / total)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    a, b, c = V[F[tri, 0]], V[F[tri, 1]], V[F[tri, 2]]
    pts = a + u[:, None] * (b - a) + v[:, None] * (c - a)
    if not normals:
        return pts, total
    nrm = np.cross(b - a, c - a)
    return pts, nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12), total


# ----------------------------------------------------------------------------- cache
def cache_root() -> Path:
    """``$QDP_CACHE/pointcloud``, created on first use."""
    d = cache_dir() / "pointcloud"
    d.mkdir(parents=True, exist_ok=True)
    return d


def cached_arrays(key: str, build: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Load ``key``.npz from :func:`cache_root`, or build it (a dict of arrays) and store it
    atomically; an unreadable file is rebuilt."""
    path = cache_root() / f"{key}.npz"
    if path.is_file():
        try:
            with np.load(path) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError, KeyError):
            pass
    data = build()
    buf = io.BytesIO()
    np.savez(buf, **data)
    write_bytes_atomic(path, buf.getvalue(), durable=False)
    return data


def file_tag(path: str | Path) -> str:
    """Ten hex digits naming a file's version (resolved path, size, modification second)."""
    path = Path(path)
    st = path.stat()
    return hashlib.sha1(f"{path.resolve()}:{st.st_size}:{int(st.st_mtime)}".encode()).hexdigest()[:10]


# ----------------------------------------------------------------------------- parts
@lru_cache(maxsize=64)
def canonical_part_points(furniture: str, part: str, variant: str = "nominal",
                          n: int = CANONICAL_POINTS, seed: int = 0) -> tuple[np.ndarray, float]:
    """Area-weighted surface sample of a part's mesh in its body frame.

    Returns ``(points (n, 3) float32 m, area m^2)``, read-only. The mesh is the FurnitureBench
    OBJ the simulator renders (for a shape variant, the derived mesh of :mod:`qdp.assembly.shapes`).
    """
    mesh = part_mesh(furniture, part, variant)
    key = f"part_{mesh.stem}_{variant}_{n}_{seed}_{file_tag(mesh)}_v{_CACHE_VERSION}"

    def build():
        V, F = load_obj(mesh)
        pts, area = sample_surface(V, F, n, np.random.default_rng(seed))
        return {"points": pts.astype(np.float32), "area": np.array(area)}

    d = cached_arrays(key, build)
    pts = d["points"]
    pts.setflags(write=False)
    return pts, float(d["area"])
