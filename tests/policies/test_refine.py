"""Model-based refinement: surface grids, trimmed ICP, and the refiner of the encoder's estimates."""

import numpy as np
import pytest
import torch

from qdp.assembly.skills import NO_CONTACT, Query, Skill
from qdp.assembly.transforms import quat_to_mat
from qdp.perception.registration import SurfaceGrid, icp_grid, rot_about
from qdp.policies.qdp.refine import GeometricRefiner, RefineConfig
from qdp.policies.qdp.states import queried_targets

torch.set_num_threads(1)


def box_surface(half, n, rng):
    """Points and outward normals uniform on an axis-aligned box's surface."""
    half = np.asarray(half, float)
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]]).repeat(2)
    face = rng.choice(6, size=n, p=areas / areas.sum())
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    p = rng.uniform(-1, 1, (n, 3)) * half
    p[np.arange(n), axis] = sign * half[axis]
    nrm = np.zeros((n, 3))
    nrm[np.arange(n), axis] = sign
    return p.astype(np.float32), nrm.astype(np.float32)


def test_surface_grid_finds_the_nearest_surface_point_and_round_trips():
    rng = np.random.default_rng(0)
    pts, nrm = box_surface((0.02, 0.01, 0.03), 4000, rng)
    grid = SurfaceGrid.build(pts, voxel=0.002, margin=0.006, normals=nrm)
    q = torch.from_numpy(pts[:300]) + torch.from_numpy(rng.normal(0, 0.0015, (300, 3)).astype(np.float32))
    near, n, ok = grid.lookup(q)
    brute = torch.cdist(q, torch.from_numpy(pts)).min(-1).values
    found = (q - near).norm(dim=-1)
    assert ok.all()
    assert (found - brute).max() <= 0.002 * 0.9  # within about half a voxel diagonal
    assert torch.allclose(n.norm(dim=-1), torch.ones(300))
    far, _, ok_far = grid.lookup(torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.0, 0.0]]))
    assert not ok_far[0] and not ok_far[1]  # outside the grid; the box centre, 1 cm from any face, beyond its reach
    again = SurfaceGrid.from_state_dict(grid.state_dict())
    assert torch.equal(again.lookup(q)[0], near)
    with pytest.raises(ValueError, match="voxel must be > 0"):
        SurfaceGrid.build(pts, voxel=0.0)
    with pytest.raises(ValueError, match="normals must match"):
        SurfaceGrid.build(pts, normals=nrm[:10])


@pytest.mark.slow
@pytest.mark.parametrize("plane", [True, False])
def test_icp_recovers_a_pose_from_millimetres_off_despite_clutter(plane):
    rng = np.random.default_rng(1)
    model, nrm = box_surface((0.015, 0.045, 0.015), 20000, rng)
    grid = SurfaceGrid.build(model, voxel=0.001, margin=0.012, normals=nrm)
    R = rot_about(torch.tensor([0.3, 1.0, 0.2]), torch.tensor(0.7))
    t = torch.tensor([0.5, 0.1, 0.2])
    seen = torch.from_numpy(model[rng.choice(len(model), 150, replace=False)])
    clutter = t + torch.from_numpy(rng.uniform(-0.1, 0.1, (60, 3)).astype(np.float32))
    scene = torch.cat([seen @ R.T + t, clutter])[None]
    R0 = (rot_about(torch.tensor([1.0, 0.0, 0.0]), torch.tensor(0.06)) @ R)[None, None]
    t0 = (t + torch.tensor([0.004, -0.003, 0.003]))[None, None]
    radii = (0.012, 0.008, 0.006, 0.004, 0.003, 0.003, 0.0025, 0.0025) * (1 if plane else 4)
    res = icp_grid(scene, grid, R0, t0, radii=radii, plane=plane)
    assert (res.t[0] - t).norm() < 0.0008
    assert res.inliers[0] >= 140
    with pytest.raises(ValueError, match="R0 must be"):
        icp_grid(scene, grid, R0[0], t0)
    with pytest.raises(ValueError, match="needs a SurfaceGrid built with normals"):
        icp_grid(scene, SurfaceGrid.build(model[:2000], voxel=0.002), R0, t0, plane=True)


@pytest.fixture(scope="module")
def scene(one_leg_env):
    """A one_leg scene at reset: its synthetic cloud, true states and a refiner."""
    from qdp.perception import SyntheticCloud

    obs, _ = one_leg_env.reset(seed=3)
    spec = one_leg_env.furniture
    cloud = SyntheticCloud(spec, n_points=1024, table=False, seed=0).cloud(obs)
    return obs, spec, cloud, GeometricRefiner(spec, "rotinv")


def _refine(refiner, obs, cloud, queries, est, prior=None):
    r = obs["robot"]
    B = len(queries)
    return refiner.refine(torch.from_numpy(np.asarray(cloud.points))[None].expand(B, -1, -1),
                          torch.as_tensor(r["ee_pos"])[None].expand(B, 3), torch.as_tensor(r["ee_quat"])[None].expand(B, 4),
                          torch.full((B,), float(np.asarray(r["gripper_width"]).reshape(-1)[0])),
                          torch.as_tensor(np.stack([q.as_array() for q in queries])), est, prior=prior)


def test_refiner_places_parts_and_holes_to_a_millimetre_from_estimates_several_off(scene):
    obs, spec, cloud, refiner = scene
    leg, top = spec.part_id("leg4"), spec.part_id("tabletop")
    queries = [Query(Skill.STABILIZE, top, NO_CONTACT), Query(Skill.GRASP, leg, NO_CONTACT), Query(Skill.INSERT, leg, 2)]
    qa = np.stack([q.as_array() for q in queries])
    tg = queried_targets(spec, qa, np.repeat(obs["parts"][None], 3, 0), np.repeat(obs["contacts"][None], 3, 0))
    rng = np.random.default_rng(0)
    off = np.array([[0.004, -0.003, 0.002], [-0.003, 0.004, 0.002], [0.003, 0.003, -0.003]])  # 5-6 mm
    est = {"part_pos": torch.tensor(tg["part_pos"] + off, dtype=torch.float32),
           "part_rot": torch.tensor(tg["part_rot"] + rng.normal(0, 0.03, (3, 2)), dtype=torch.float32),
           "contact_pos": torch.tensor(tg["contact_pos"] + rng.normal(0, 0.004, (3, 3)), dtype=torch.float32)}
    out, info = _refine(refiner, obs, cloud, queries, est)
    before = np.linalg.norm(est["part_pos"].numpy() - tg["part_pos"], axis=1)
    after = np.linalg.norm(out["part_pos"].numpy() - tg["part_pos"], axis=1)
    assert before.min() > 0.005
    assert after[0] < 0.0005 and after[1] < 0.0015 and after[2] < 0.0015, after
    assert np.linalg.norm(out["contact_pos"][2].numpy() - tg["contact_pos"][2]) < 0.001
    assert info["part_ok"].all() and info["contact_ok"][2] and not info["contact_ok"][:2].any()
    # the rotation features are the true ones again (leg axis, tabletop heading)
    assert np.abs(out["part_rot"].numpy() - tg["part_rot"]).max() < 0.02
    # a contact-less query keeps its zero contact estimate
    assert torch.equal(out["contact_pos"][:2], est["contact_pos"][:2])


def test_a_fit_far_from_the_estimate_is_rejected_and_the_estimate_kept(scene):
    obs, spec, cloud, refiner = scene
    leg = spec.part_id("leg4")
    q = [Query(Skill.GRASP, leg, NO_CONTACT)]
    tg = queried_targets(spec, q[0].as_array(), obs["parts"], obs["contacts"])
    est = {"part_pos": torch.tensor(tg["part_pos"] + [0.0, 0.0, 0.25], dtype=torch.float32)[None],  # in mid-air
           "part_rot": torch.tensor(tg["part_rot"], dtype=torch.float32)[None], "contact_pos": torch.zeros(1, 3)}
    out, info = _refine(refiner, obs, cloud, q, est)
    assert not info["part_ok"][0]
    assert torch.equal(out["part_pos"], est["part_pos"])
    off = GeometricRefiner(spec, "rotinv", RefineConfig(skills=("insert",)))
    est_near = {**est, "part_pos": torch.tensor(tg["part_pos"] + 0.004, dtype=torch.float32)[None]}
    out2, info2 = _refine(off, obs, cloud, q, est_near)  # grasp is not among its skills
    assert torch.equal(out2["part_pos"], est_near["part_pos"]) and not info2["part_ok"].any()


def test_the_robot_mask_drops_the_hand_and_keeps_the_furniture(scene):
    from qdp.perception.types import robot_label

    obs, spec, cloud, refiner = scene
    r = obs["robot"]
    keep = refiner.robot_mask(torch.from_numpy(np.asarray(cloud.points))[None], torch.as_tensor(r["ee_pos"])[None],
                              torch.as_tensor(r["ee_quat"])[None],
                              torch.tensor([float(np.asarray(r["gripper_width"]).reshape(-1)[0])]))[0].numpy()
    lab = np.asarray(cloud.labels)
    robot = lab == robot_label(spec.n_parts)
    assert robot.sum() > 50
    assert keep[robot].mean() < 0.05 and keep[~robot].mean() > 0.98


def test_tracking_holds_a_part_and_a_hole_the_encoder_loses(scene):
    obs, spec, cloud, refiner = scene
    leg = spec.part_id("leg4")
    q = [Query(Skill.INSERT, leg, 1)]
    tg = queried_targets(spec, q[0].as_array()[None], obs["parts"][None], obs["contacts"][None])
    good = {"part_pos": torch.tensor(tg["part_pos"] + 0.003, dtype=torch.float32),
            "part_rot": torch.tensor(tg["part_rot"], dtype=torch.float32),
            "contact_pos": torch.tensor(tg["contact_pos"] + 0.003, dtype=torch.float32)}
    _, info = _refine(refiner, obs, cloud, q, good)
    assert info["part_ok"][0] and info["contact_ok"][0]
    prior = {k: info[k] for k in ("part_R", "part_t", "part_ok", "base_R", "base_t", "base_ok", "contact_pos")}
    prior["contact_ok"] = info["contact_ok"]
    # the next step the encoder is lost: the leg 5 cm off, the contact at another hole
    other = obs["contacts"][2, :3]
    lost = {"part_pos": good["part_pos"] + torch.tensor([0.05, 0.0, 0.0]), "part_rot": good["part_rot"],
            "contact_pos": torch.tensor(other + 0.002, dtype=torch.float32)[None]}
    untracked, _ = _refine(refiner, obs, cloud, q, lost)
    assert np.linalg.norm(untracked["contact_pos"][0].numpy() - other) < 0.001  # follows the encoder's hole
    tracked, info2 = _refine(refiner, obs, cloud, q, lost, prior=prior)
    assert np.linalg.norm(tracked["contact_pos"][0].numpy() - tg["contact_pos"][0]) < 0.001
    assert np.linalg.norm(tracked["part_pos"][0].numpy() - tg["part_pos"][0]) < 0.0015
    assert info2["part_ok"][0] and info2["contact_ok"][0]
