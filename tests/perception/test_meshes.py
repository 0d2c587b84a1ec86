"""Part meshes: trimesh loading keeps the file's triangles, the sampler keeps the shipped clouds."""

import hashlib

import numpy as np
import pytest

from qdp.perception import meshes
from qdp.perception.meshes import cached_arrays, load_obj, part_mesh, sample_surface

# sha1 of float32 points of sample_surface(..., 2048, default_rng(7)), drawn by the hand-written
# OBJ loader and sampler that trained the shipped models (qdp before trimesh)
SHIPPED = {
    ("leg4", "nominal"): ("64187146aeadd272a2a7fb1ee3c85b377ca28a62", 0.013602498660089123),
    ("leg4", "twisted"): ("b39c7c405c872c736f766dcec8b93e62976d6c6b", 0.013526968741390711),
    ("tabletop", "nominal"): ("fd1129a773bad3b2d48ce37e8fe4f56de4dd1590", 0.1188131741661909),
}


@pytest.fixture
def private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("QDP_CACHE", str(tmp_path))
    return tmp_path


def test_load_keeps_the_files_triangles_in_order(tmp_path):
    # three objects with normals and texture coordinates (as FurnitureBench's meshes): trimesh
    # splits the vertices and reads the objects last-first; load_obj gives the file's triangles
    obj = tmp_path / "three.obj"
    obj.write_text("o a\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvn 0 0 1\nvn 0 0 -1\n"
                   "f 1/1/1 2/2/1 4/1/2\nf 4/1/1 3/2/2 1/2/1\no b\nv 0 0 2\nv 1 0 2\nv 0 1 2\n"
                   "f 5//1 6//2 7//1\no c\nf 7//2 6//2 5//1\n")
    V, F = load_obj(obj)
    want = np.array([[[0, 0, 0], [1, 0, 0], [1, 1, 0]], [[1, 1, 0], [0, 1, 0], [0, 0, 0]],
                     [[0, 0, 2], [1, 0, 2], [0, 1, 2]], [[0, 1, 2], [1, 0, 2], [0, 0, 2]]], float)
    np.testing.assert_array_equal(V[F], want)


def test_a_file_without_faces_is_refused(tmp_path):
    obj = tmp_path / "empty.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\n")
    with pytest.raises(ValueError, match="no vertices or faces"):
        load_obj(obj)


@pytest.mark.parametrize("part,variant", list(SHIPPED))
def test_surface_samples_are_the_shipped_ones(part, variant, private_cache):
    V, F = load_obj(part_mesh("square_table", part, variant))
    pts, area = sample_surface(V, F, 2048, np.random.default_rng(7))
    digest, shipped_area = SHIPPED[(part, variant)]
    assert hashlib.sha1(pts.astype(np.float32).tobytes()).hexdigest() == digest
    assert area == shipped_area


def test_samples_lie_on_the_surface_with_unit_normals():
    V = np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0], [0, 0, 3]], float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    pts, nrm, area = sample_surface(V, F, 4000, np.random.default_rng(0), normals=True)
    assert area == pytest.approx(1.0 + 1.5)
    on_xy, on_yz = np.isclose(pts[:, 2], 0), np.isclose(pts[:, 0], 0)
    assert np.all(on_xy | on_yz)
    assert on_yz.mean() == pytest.approx(0.6, abs=0.03)  # area-weighted: 1.5 of 2.5
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0)


def test_cache_builds_once_and_rebuilds_a_corrupt_file(private_cache):
    calls = []

    def build():
        calls.append(1)
        return {"x": np.arange(3.0)}

    np.testing.assert_array_equal(cached_arrays("k", build)["x"], np.arange(3.0))
    np.testing.assert_array_equal(cached_arrays("k", build)["x"], np.arange(3.0))
    assert len(calls) == 1
    (meshes.cache_root() / "k.npz").write_bytes(b"torn")
    cached_arrays("k", build)
    assert len(calls) == 2
