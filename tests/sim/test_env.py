"""The gymnasium environments: determinism, randomness, observations, cameras, bad input."""

import gymnasium as gym
import numpy as np
import pytest

from qdp.assembly import square_table
from qdp.assembly.transforms import rot6d_action
from qdp.assembly.transforms import rot_z
from qdp.sim.env import AssemblyEnv
from qdp.sim.randomness import DEFAULT_LAYOUT, HIGH_LAYOUTS, LEVELS, layout_ok, sample_layout
import qdp.sim  # noqa: F401  (registers the environments)

R_DOWN = np.diag([1.0, -1.0, -1.0])


def _flat(obs):
    out = []
    for k in sorted(obs):
        v = obs[k]
        out += _flat(v) if isinstance(v, dict) else [np.asarray(v)]
    return out


def _roll(env, seed, n=15):
    obs, _ = env.reset(seed=seed)
    traj = [_flat(obs)]
    for k in range(n):
        a = rot6d_action([0.45 + 0.01 * k, 0.05, 0.2], rot_z(0.05 * k) @ R_DOWN, 1.0 if k > 8 else -1.0)
        obs, *_ = env.step(a)
        traj.append(_flat(obs))
    return traj


def test_registered_ids_make_environments():
    env = gym.make("qdp/OneLeg-v0", randomness="low")
    obs, info = env.reset(seed=1)
    assert obs["parts"].shape == (5, 7) and obs["contacts"].shape == (4, 7)
    assert env.unwrapped.furniture.targets == ("leg4",)
    env.close()


def test_same_seed_gives_bit_identical_observations(one_leg_env):
    a = _roll(one_leg_env, 7)
    b = _roll(one_leg_env, 7)
    for x, y in zip(a, b):
        for u, v in zip(x, y):
            assert np.array_equal(u, v)
    c = _roll(one_leg_env, 8, n=0)
    assert not all(np.array_equal(u, v) for u, v in zip(a[0], c[0]))  # another seed, another reset


def test_a_fresh_environment_reproduces_the_same_seed():
    e1, e2 = AssemblyEnv(furniture="one_leg"), AssemblyEnv(furniture="one_leg")
    for x, y in zip(_roll(e1, 3, n=5), _roll(e2, 3, n=5)):
        for u, v in zip(x, y):
            assert np.array_equal(u, v)


@pytest.mark.parametrize("name", ["low", "med"])
def test_randomness_levels_stay_within_their_bounds(name):
    spec = square_table()
    lv = LEVELS[name]
    rng = np.random.default_rng(0)
    layouts = np.array([sample_layout(spec, name, rng) for _ in range(40)])
    dev = layouts - DEFAULT_LAYOUT
    assert np.all(np.abs(dev[..., :2]) <= lv.pos + 1e-12)
    assert np.all(np.abs(dev[..., 2]) <= lv.yaw + 1e-12)
    assert all(layout_ok(spec, L) for L in layouts)
    # and they actually vary over most of the range
    assert np.abs(dev[..., :2]).max() > 0.7 * lv.pos


def test_high_randomness_uses_the_stored_layouts():
    spec = square_table()
    rng = np.random.default_rng(0)
    seen = {tuple(sample_layout(spec, "high", rng).ravel()) for _ in range(30)}
    assert seen == {tuple(L.ravel()) for L in HIGH_LAYOUTS}
    assert all(layout_ok(spec, L) for L in HIGH_LAYOUTS)


def test_reset_places_parts_at_rest_inside_the_workspace(one_leg_env):
    obs, _ = one_leg_env.reset(seed=0)
    for _ in range(5):
        obs, *_ = one_leg_env.step(rot6d_action([0.45, 0.0, 0.3], R_DOWN, -1))
    z = obs["parts"][:, 2]
    assert z[0] == pytest.approx(0.015625, abs=1e-3)  # tabletop lying flat
    assert np.allclose(z[1:], 0.05625, atol=1e-3)  # legs standing on their pegs
    assert np.all((obs["parts"][:, 0] > 0.37) & (obs["parts"][:, 0] < 0.68))


def test_cameras_render_rgb_depth_and_part_segmentation():
    env = AssemblyEnv(furniture="square_table", cameras=("front", "wrist"), image_size=(96, 128))
    obs, _ = env.reset(seed=0)
    for cam in ("front", "wrist"):
        img = obs["images"][cam]
        assert img["rgb"].shape == (96, 128, 3) and img["rgb"].dtype == np.uint8
        assert img["depth"].shape == (96, 128) and img["depth"].dtype == np.float32
        assert img["segmentation"].shape == (96, 128)
    seg = obs["images"]["front"]["segmentation"]
    labels = set(np.unique(seg).tolist())
    assert {1, 2, 3, 4, 5, 6} <= labels  # tabletop, four legs, robot
    depth = obs["images"]["front"]["depth"]
    assert 0.3 < np.median(depth[seg == 1]) < 1.5  # the tabletop is within a metre or so
    cal = env.camera_calibration("front")
    assert cal["intrinsics"].shape == (3, 3) and cal["cam_to_world"].shape == (4, 4)
    # The tabletop's centre projects inside the image through the calibration.
    T = cal["cam_to_world"]
    p_cam = np.linalg.inv(T) @ np.append(obs["parts"][0, :3], 1.0)
    uv = cal["intrinsics"] @ p_cam[:3]
    u, v = uv[:2] / uv[2]
    assert 0 <= u < 128 and 0 <= v < 96 and p_cam[2] > 0
    assert seg[int(round(v)), int(round(u))] == 1
    env.close()


def test_bad_actions_raise_clear_errors(one_leg_env):
    one_leg_env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        one_leg_env.step(np.zeros(7))
    bad = rot6d_action([0.45, 0, 0.2], R_DOWN, 1)
    bad[0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        one_leg_env.step(bad)
    bad[0] = np.inf
    with pytest.raises(ValueError, match="NaN or infinite"):
        one_leg_env.step(bad)
    degenerate = np.concatenate([[0.45, 0, 0.2], [1, 0, 0, 1, 0, 0], [1]])
    with pytest.raises(ValueError, match="parallel"):
        one_leg_env.step(degenerate)


def test_targets_outside_the_workspace_are_clipped_and_reported(one_leg_env):
    one_leg_env.reset(seed=0)
    obs, _, _, _, info = one_leg_env.step(rot6d_action([0.45, 0.0, -0.3], R_DOWN, -1))
    assert info["action_clipped"]
    assert one_leg_env.sim.target_pos[2] == 0.0
    _, _, _, _, info = one_leg_env.step(rot6d_action([0.45, 0.0, 0.3], R_DOWN, -1))
    assert not info["action_clipped"]


def test_unknown_names_raise():
    with pytest.raises(ValueError, match="furniture"):
        AssemblyEnv(furniture="chair")
    with pytest.raises(ValueError, match="robot"):
        AssemblyEnv(robot="ur5")
    with pytest.raises(ValueError, match="randomness"):
        AssemblyEnv(randomness="extreme")
    with pytest.raises(ValueError, match="camera"):
        AssemblyEnv(cameras=("ceiling",))
    with pytest.raises(ValueError, match="reset options"):
        AssemblyEnv(furniture="one_leg").reset(seed=0, options={"colour": "red"})


def test_quaternion_and_delta_action_modes():
    env = AssemblyEnv(furniture="one_leg", rotation="quat")
    env.reset(seed=0)
    q = np.array([0.0, 1.0, 0.0, 0.0])  # R_DOWN as a quaternion (w, x, y, z)
    for _ in range(10):
        obs, *_ = env.step(np.concatenate([[0.5, 0.05, 0.25], q, [-1]]))
    assert np.linalg.norm(obs["robot"]["ee_pos"] - [0.5, 0.05, 0.25]) < 0.01
    env = AssemblyEnv(furniture="one_leg", action_mode="delta")
    obs, _ = env.reset(seed=0)
    start = obs["robot"]["ee_pos"].copy()
    for _ in range(10):
        obs, *_ = env.step(np.array([0.0, 0.0, -0.01, 0, 0, 0, 1, -1]))
    assert obs["robot"]["ee_pos"][2] < start[2] - 0.05


def test_unstable_simulation_ends_the_episode_cleanly(one_leg_env):
    one_leg_env.reset(seed=0)
    one_leg_env.push_part("leg1", linear_velocity=(1e12, 0, 0))
    obs, reward, terminated, truncated, info = one_leg_env.step(rot6d_action([0.45, 0, 0.3], R_DOWN, -1))
    assert info["sim_unstable"] and terminated and not info["success"]
    assert all(np.all(np.isfinite(v)) for v in _flat(obs))
    obs, info = one_leg_env.reset(seed=0)  # and the environment is usable again
    obs, _, terminated, _, info = one_leg_env.step(rot6d_action([0.45, 0, 0.3], R_DOWN, -1))
    assert not info["sim_unstable"] and not terminated


def test_state_save_and_restore_reproduces_the_future(one_leg_env):
    one_leg_env.reset(seed=4)
    for k in range(5):
        one_leg_env.step(rot6d_action([0.45, 0.02 * k, 0.2], R_DOWN, -1))
    state = one_leg_env.get_state()
    actions = [rot6d_action([0.5, -0.02 * k, 0.15], R_DOWN, 1) for k in range(5)]
    first = [one_leg_env.step(a)[0]["parts"] for a in actions]
    one_leg_env.reset(seed=99)
    one_leg_env.set_state(state)
    second = [one_leg_env.step(a)[0]["parts"] for a in actions]
    for x, y in zip(first, second):
        assert np.array_equal(x, y)
    with pytest.raises(ValueError, match="state has shape"):
        one_leg_env.set_state(state[:-1])


def test_pre_assembled_legs_and_tabletop_in_corner():
    env = AssemblyEnv(furniture="square_table")
    obs, info = env.reset(seed=0, options={"assembled": {"leg1": "hole2", "leg3": "hole4"}, "tabletop_in_corner": True})
    assert info["assembled"] == {"leg1": "hole2", "leg3": "hole4"}
    for _ in range(10):
        obs, _, _, _, info = env.step(rot6d_action([0.45, -0.1, 0.3], R_DOWN, -1))
    assert info["assembled"] == {"leg1": "hole2", "leg3": "hole4"}
    assert obs["assembled"].tolist() == [0, 1, 0, 1, 0]
    from qdp.assembly.predicates import stabilized

    assert stabilized(env.furniture, env.scene_state())


def test_pushing_the_tabletop_moves_it_with_its_legs():
    env = AssemblyEnv(furniture="square_table")
    env.reset(seed=0, options={"assembled": {"leg2": "hole1"}})
    before = env.scene_state().part_poses
    env.push_part("tabletop", linear_velocity=(-0.3, 0.2, 0.0), angular_velocity=(0, 0, 1.0))
    for _ in range(5):
        _, _, _, _, info = env.step(rot6d_action([0.45, -0.1, 0.3], R_DOWN, -1))
    after = env.scene_state().part_poses
    assert np.linalg.norm(after[0][:2, 3] - before[0][:2, 3]) > 0.01
    assert info["assembled"] == {"leg2": "hole1"}  # the leg stayed screwed in


def test_twisted_leg_variant():
    env = AssemblyEnv(furniture="one_leg", shape_variants={"leg4": "twisted"})
    obs, _ = env.reset(seed=0)
    m = env.sim.model
    names = [m.geom(g).name for g in range(m.ngeom) if m.geom_bodyid[g] == m.body("leg4").id]
    assert {"leg4_col", "leg4_col1", "leg4_col2", "leg4_col3"} <= set(names)
    with pytest.raises(ValueError, match="shape variant"):
        AssemblyEnv(shape_variants={"leg4": "bent"})
    with pytest.raises(ValueError, match="legs"):
        AssemblyEnv(shape_variants={"tabletop": "twisted"})
