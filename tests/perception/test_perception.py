"""Point clouds: synthetic composition, sampling, augmentation, fusion, the real-rig pipeline, CLI."""

import argparse
import json

import numpy as np
import pytest
import torch

from qdp.assembly.transforms import mat_to_quat, quat_to_mat, rot_x, rot_z
from qdp.perception import (
    PipelineConfig,
    PointCloud,
    RenderedCloud,
    RGBDFrame,
    SyntheticCloud,
    farthest_point_sample,
    fuse,
    preprocess,
    random_sample,
    voxel_downsample,
)
from qdp.perception.augment import CloudAugment, visible_mask
from qdp.perception.rendered import frames_from_env, simulation_pipeline
from qdp.perception.sampling import covering_radius, nearest_distances
from qdp.perception.types import CloudSource

torch.set_num_threads(1)
P = 5  # square table parts


@pytest.fixture(scope="module")
def env():
    from qdp.sim.env import AssemblyEnv

    e = AssemblyEnv(furniture="square_table", randomness="med")
    yield e
    e.close()


@pytest.fixture(scope="module")
def scene(env):
    obs, _ = env.reset(seed=5)
    return obs, frames_from_env(env)


def _pose7(pos, R):
    return np.concatenate([pos, mat_to_quat(R)])


def _known_poses():
    up = rot_x(np.pi / 2)
    return np.array([
        _pose7([0.55, 0.02, 0.0156], up),
        _pose7([0.40, -0.17, 0.05625], rot_z(0.3) @ up),
        _pose7([0.46, -0.17, 0.05625], up),
        _pose7([0.53, -0.17, 0.05625], rot_z(-0.5) @ up),
        _pose7([0.45, 0.15, 0.05], rot_x(0.4) @ up),  # a tilted leg in the air
    ])


EE_POS, EE_QUAT = np.array([0.45, 0.0, 0.30]), mat_to_quat(np.diag([1.0, -1.0, -1.0]))


# ------------------------------------------------------------------ synthetic
def test_composition_on_known_poses_puts_each_label_on_its_part():
    sc = SyntheticCloud("square_table", n_points=4096, seed=0)
    assert isinstance(sc, CloudSource)
    poses = _known_poses()
    c = sc.compose(poses, EE_POS, EE_QUAT, 0.08, rng=np.random.default_rng(1))
    assert c.points.shape == (4096, 3) and c.points.dtype == np.float32 and c.labels.dtype == np.int16
    counts = np.bincount(c.labels, minlength=P + 2)
    assert {k: int(v) for k, v in enumerate(counts)} == sc.budgets and counts.min() >= 16
    spec = sc.spec
    for i, part in enumerate(spec.parts):  # back in the part frame, inside the part's box
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = quat_to_mat(poses[i, 3:]), poses[i, :3]
        local = (c.points[c.labels == 1 + i] - T[:3, 3]) @ T[:3, :3]
        half = np.array(part.half_extents) + 1e-3
        assert np.all(np.abs(local - part.bbox_center) <= half), part.name
    table = c.points[c.labels == 0]
    assert np.all(table[:, 2] >= -1e-6) and np.mean(np.abs(table[:, 2]) < 1e-6) > 0.8  # table plane (+ fixture)
    grip = c.points[c.labels == P + 1]
    assert np.linalg.norm(grip - EE_POS, axis=1).max() < 0.25
    # opening the gripper moves the fingers apart along the hand's y axis
    closed = sc.compose(poses, EE_POS, EE_QUAT, 0.0, rng=np.random.default_rng(1), shuffle=False)
    opened = sc.compose(poses, EE_POS, EE_QUAT, 0.08, rng=np.random.default_rng(1), shuffle=False)
    g_c, g_o = closed.points[closed.labels == P + 1], opened.points[opened.labels == P + 1]
    moved = np.linalg.norm(g_o - g_c, axis=1)
    assert np.isclose(moved.max(), 0.04, atol=1e-4) and np.sum(moved < 1e-6) > 0.5 * len(moved)  # hand static


def test_compose_batch_matches_numpy_geometry_and_counts():
    sc = SyntheticCloud("square_table", n_points=1024, seed=0)
    poses = np.stack([_known_poses()] * 3)
    pts, lab = sc.compose_batch(torch.tensor(poses), torch.tensor(np.stack([EE_POS] * 3)), torch.tensor(np.stack([EE_QUAT] * 3)),
                                torch.tensor([0.02] * 3), generator=torch.Generator().manual_seed(0))
    assert pts.shape == (3, 1024, 3) and lab.shape == (3, 1024)
    dense = sc.compose(poses[0], EE_POS, EE_QUAT, 0.02, n_points=60000)
    for L in range(P + 2):
        d = nearest_distances(pts[0][lab[0] == L], torch.from_numpy(dense.points[dense.labels == L]))
        assert float(d.max()) < 0.01, L
    assert not torch.equal(pts[0], pts[1])  # different windows / shuffles per cloud


def test_synthetic_cloud_coincides_with_rendered_depth(env, scene):
    obs, frames = scene
    dense = SyntheticCloud(env.furniture, n_points=150000, seed=0).cloud(obs)
    ren = fuse(frames, 0.05, 3.0)
    for L in range(1, P + 2):
        r = ren.points[ren.labels == L]
        if L == P + 1:  # the rendered robot is the whole arm: keep what lies near the tool
            r = r[np.linalg.norm(r - obs["robot"]["ee_pos"], axis=1) < 0.15]
        assert len(r) > 50, L
        d = nearest_distances(torch.from_numpy(r[::2]), torch.from_numpy(dense.points[dense.labels == L])).numpy()
        assert np.median(d) < 0.0015 and np.percentile(d, 95) < 0.004, (L, np.median(d), np.percentile(d, 95))


def test_twisted_variant_changes_the_leg_cloud():
    poses = _known_poses()
    nom = SyntheticCloud("square_table", 8192, table=False, gripper=False).compose(poses, shuffle=False)
    tw = SyntheticCloud("square_table", 8192, table=False, gripper=False, shape_variant={"leg4": "twisted"}).compose(poses, shuffle=False)
    assert sorted(np.unique(nom.labels)) == [1, 2, 3, 4, 5]
    d4 = nearest_distances(torch.from_numpy(tw.points[tw.labels == 5]), torch.from_numpy(nom.points[nom.labels == 5]))
    d1 = nearest_distances(torch.from_numpy(tw.points[tw.labels == 2]), torch.from_numpy(nom.points[nom.labels == 2]))
    assert float(d4.max()) > 0.004 and float(d1.max()) < 0.004


def test_synthetic_bad_input_is_refused():
    sc = SyntheticCloud("square_table", 512)
    with pytest.raises(ValueError, match=r"shape \(5, 7\)"):
        sc.compose(np.zeros((4, 7)), EE_POS, EE_QUAT, 0.0)
    bad = _known_poses()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        sc.compose(bad, EE_POS, EE_QUAT, 0.0)
    with pytest.raises(ValueError, match="ee_pos"):
        sc.compose(_known_poses())
    with pytest.raises(ValueError, match="robot"):
        sc.cloud({"parts": _known_poses()})
    with pytest.raises(ValueError, match="n_points"):
        SyntheticCloud("square_table", 0)


# ------------------------------------------------------------------ sampling
def test_fps_gives_distinct_points_covering_no_worse_than_random():
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(4, 2000, 3, generator=g) * torch.tensor([0.4, 0.4, 0.05])
    idx = farthest_point_sample(pts, 256)
    assert idx.shape == (4, 256)
    for b in range(4):
        assert len(set(idx[b].tolist())) == 256
        r_fps = covering_radius(pts[b], pts[b][idx[b]])
        r_rand = covering_radius(pts[b], pts[b][random_sample(pts[b], 256, generator=g)])
        assert r_fps <= r_rand
    # single cloud, numpy input
    assert farthest_point_sample(pts[0].numpy(), 10).shape == (10,)


def test_fewer_points_than_requested_are_padded_by_repetition():
    pts = torch.rand(2, 7, 3)
    idx = farthest_point_sample(pts, 20)
    assert idx.shape == (2, 20)
    assert torch.equal(idx[:, 7:14], idx[:, :7]) and set(idx[0, :7].tolist()) == set(range(7))
    r = random_sample(pts, 20)
    assert r.shape == (2, 20) and set(r[0, :7].tolist()) == set(range(7))
    for f in (lambda: farthest_point_sample(torch.zeros(0, 3), 4), lambda: random_sample(torch.zeros(1, 0, 3), 4)):
        with pytest.raises(ValueError, match="empty"):
            f()
    with pytest.raises(ValueError, match="positive"):
        farthest_point_sample(pts, 0)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        farthest_point_sample(torch.zeros(5, 2), 3)


def test_voxel_downsample_keeps_one_point_per_voxel_with_labels():
    pts = torch.tensor([[0.001, 0.001, 0.0], [0.003, 0.002, 0.0], [0.012, 0.0, 0.0], [0.0131, 0.0, 0.0]])
    lab = torch.tensor([1, 1, 2, 3])
    out, ol = voxel_downsample(pts, 0.01, labels=lab, origin=[0, 0, 0])
    assert out.shape == (2, 3) and min(ol.tolist()) == 1
    assert torch.allclose(out[0], torch.tensor([0.002, 0.0015, 0.0]))
    batch = voxel_downsample(torch.stack([pts, pts * 10]), 0.01)
    assert [len(b) for b in batch] == [2, 4]
    with pytest.raises(ValueError, match="positive"):
        voxel_downsample(pts, 0.0)


# ------------------------------------------------------------------ augmentation
def test_augmentations_keep_counts_and_do_what_they_say():
    rng = np.random.default_rng(0)
    pts = rng.random((1000, 3)).astype(np.float32)
    n = CloudAugment(noise=0.002, dropout=0.0)(pts, np.random.default_rng(1))
    assert n.shape == pts.shape and n.dtype == np.float32 and 0.0015 < float((n - pts).std()) < 0.0025
    d = CloudAugment(noise=0.0, dropout=0.3)(pts, np.random.default_rng(2))
    assert d.shape == pts.shape and 0.6 < len(np.unique(d, axis=0)) / 1000 < 0.8
    assert np.isin(d.view([("", d.dtype)] * 3), pts.view([("", pts.dtype)] * 3)).all()  # copies of kept points
    # a sphere seen from one side: only the near half survives hidden-point removal
    g = torch.Generator().manual_seed(0)
    s = torch.randn(4000, 3, generator=g)
    s = 0.05 * s / s.norm(dim=1, keepdim=True)
    vis = visible_mask(s, [[0.5, 0.0, 0.0]], angular_resolution_deg=1.0, depth_tolerance=0.01)
    assert bool((s[vis][:, 0] > -0.005).all()) and float(vis[s[:, 0] > 0.03].float().mean()) > 0.97
    assert 0.25 < float(vis.float().mean()) < 0.55
    sn = s.numpy()
    h = CloudAugment(noise=0.0, dropout=0.0, viewpoints=((0.5, 0.0, 0.0),), angular_resolution_deg=1.0)(sn, rng)
    assert h.shape == sn.shape and bool((h[:, 0] > -0.005).all()) and not np.shares_memory(h, sn)
    with pytest.raises(ValueError, match="dropout"):
        CloudAugment(dropout=1.0)


# ------------------------------------------------------------------ fusion / real rig
def _frame(**kw):
    base = dict(depth=np.full((4, 6), 0.5, np.float32), intrinsics=np.array([[5.0, 0, 2.5], [0, 5.0, 1.5], [0, 0, 1]]),
                cam_to_world=np.eye(4), name="cam")
    base.update(kw)
    return RGBDFrame(**base)


def test_fusion_back_projects_and_drops_missing_depth():
    d = np.full((4, 6), 0.5, np.float32)
    d[0, 0], d[1, 1], d[2, 2] = np.nan, 0.0, np.inf
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    c = fuse([_frame(depth=d, cam_to_world=T)])
    assert len(c) == 24 - 3 and np.allclose(c.points[:, 2], 3.5) and np.all(c.labels == -1)
    raw = _frame(depth=np.full((4, 6), 500, np.uint16), depth_scale=0.001)
    assert np.allclose(fuse([raw]).points[:, 2], 0.5)
    with pytest.raises(ValueError, match="no valid depth"):
        fuse([_frame(depth=np.full((4, 6), np.nan, np.float32))])


@pytest.mark.parametrize("kw, msg", [
    (dict(intrinsics=np.eye(4)), r"\(3, 3\)"),
    (dict(intrinsics=np.array([[5.0, 0, 300], [0, 5.0, 200], [0, 0, 1]])), "principal point"),
    (dict(cam_to_world=np.eye(3)), r"\(4, 4\)"),
    (dict(cam_to_world=np.diag([2.0, 1, 1, 1])), "rigid"),
    (dict(segmentation=np.zeros((3, 3))), "segmentation"),
    (dict(depth=np.zeros((0, 0))), "non-empty"),
])
def test_mismatched_calibration_is_refused(kw, msg):
    with pytest.raises(ValueError, match=msg):
        _frame(**kw)


@pytest.mark.slow
def test_pipeline_output_lies_on_surfaces_and_removes_the_table(env, scene):
    obs, frames = scene
    dense = SyntheticCloud(env.furniture, n_points=200000, gripper=False, seed=1).cloud(obs)
    cfg = simulation_pipeline(2048, remove_plane=False, crop_max=(0.7315, 0.27, 0.20))  # below the hand
    cloud, stats = preprocess(frames, cfg, return_stats=True)
    assert len(cloud) == 2048 and not stats["padded"]
    d = nearest_distances(torch.from_numpy(cloud.points), torch.from_numpy(dense.points)).numpy()
    assert np.mean(d < 0.005) >= 0.95
    assert np.mean(np.abs(cloud.points[:, 2]) < 0.003) > 0.3  # the table is there ...
    cfg.plane.remove = True
    no_table, st = preprocess(frames, cfg, return_stats=True)
    assert abs(st["plane"][2]) > 0.99 and abs(st["plane"][3]) < 0.003
    assert np.mean(np.abs(no_table.points[:, 2]) < 0.003) < 0.02  # ... and gone when asked
    d = nearest_distances(torch.from_numpy(no_table.points), torch.from_numpy(dense.points)).numpy()
    assert np.mean(d < 0.005) >= 0.95
    assert set(np.unique(no_table.labels)) <= set(range(P + 1)) and 1 in no_table.labels


def test_pipeline_pads_when_the_crop_holds_few_points(scene):
    _, frames = scene
    cfg = simulation_pipeline(4096, crop_min=(0.3115, -0.27, 0.02), crop_max=(0.7315, 0.27, 0.20))
    cfg.plane.remove = True
    cloud, stats = preprocess(frames, cfg, return_stats=True)
    assert stats["after_outliers"] < 4096 and stats["padded"] and len(cloud) == 4096
    with pytest.raises(ValueError, match="crop box"):
        preprocess(frames, simulation_pipeline(crop_min=(5.0, 5.0, 5.0), crop_max=(6.0, 6.0, 6.0)))
    with pytest.raises(ValueError, match="no frames"):
        preprocess([], cfg)


def test_pipeline_config_file_errors_are_clear(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"crop_min": [0, 0, 0], "crop_max": [1, 1, 1], "voxel": 0.01}))
    with pytest.raises(ValueError, match="unknown keys"):
        PipelineConfig.from_json(p)
    p.write_text(json.dumps({"crop_min": [0, 0, 0], "crop_max": [1, 1, -1]}))
    with pytest.raises(ValueError, match="crop_min"):
        PipelineConfig.from_json(p)
    with pytest.raises(ValueError, match="does not exist"):
        PipelineConfig.from_json(tmp_path / "missing.json")


@pytest.mark.slow
def test_rendered_cloud_source(env, scene):
    obs, _ = scene
    rc = RenderedCloud(env, n_points=1024)
    c = rc.cloud(obs)
    assert isinstance(rc, CloudSource) and len(c) == 1024 and c.points.dtype == np.float32
    assert set(np.unique(c.labels)) == set(range(P + 2))
    with pytest.raises(ValueError, match="unknown cameras"):
        RenderedCloud(env, cameras=("nope",))


# ------------------------------------------------------------------ CLI
def _cli(argv):
    from qdp.cli.pointcloud import register

    p = argparse.ArgumentParser(prog="qdp")
    register(p.add_subparsers(dest="command", required=True))
    a = p.parse_args(argv)
    return a.func(a)


@pytest.mark.slow
def test_cli_capture_preprocess_show(tmp_path, capsys):
    from PIL import Image

    cap = tmp_path / "cap"
    assert _cli(["pointcloud", "capture", "--seed", "2", "--size", "160x120", "--out", str(cap)]) == 0
    cal = json.loads((cap / "calibration.json").read_text())
    assert [c["name"] for c in cal["cameras"]] == ["front", "rear", "left", "right"]
    out = tmp_path / "cloud.npz"
    assert _cli(["pointcloud", "preprocess", str(cap / "calibration.json"), "--config", "configs/pointcloud/rig_sim.json",
                 "--n-points", "1024", "--out", str(out), "--png", str(tmp_path / "c.png")]) == 0
    cloud = PointCloud.load(out)
    assert len(cloud) == 1024 and np.mean(np.abs(cloud.points[:, 2]) < 0.003) < 0.05  # plane removed
    png = tmp_path / "s.png"
    assert _cli(["pointcloud", "show", "--npz", str(out), "--view", "top", "--out", str(png)]) == 0
    img = np.array(Image.open(png))
    assert img.shape == (480, 640, 3) and len(np.unique(img.reshape(-1, 3), axis=0)) > 20
    assert _cli(["pointcloud", "show", "--seed", "2", "--n-points", "1024", "--out", str(tmp_path / "syn.png"),
                 "--eye", "1,0,0.6", "--target", "0.5,0,0"]) == 0
    with pytest.raises(ValueError, match="does not exist"):
        _cli(["pointcloud", "preprocess", str(tmp_path / "none.json"), "--config", "configs/pointcloud/rig_sim.json"])
