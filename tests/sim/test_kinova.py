"""The Kinova Gen3 with a Robotiq 2F-85 (issue 20): the description checked against Kinova's and
Robotiq's published figures, the gripper driven as the real one is, the same spaces as the Panda,
and the scripted expert on it.

The description is read from robosuite 1.5.2's wheel, installed without its dependencies by
``scripts/setup.sh``; robosuite itself is never imported (checked below).
"""

import sys

import mujoco
import numpy as np
import pytest

from qdp.assembly.transforms import quat_to_mat, rot6d_action
from qdp.expert.config import ExpertConfig, for_robot
from qdp.sim.core import AssemblySim, SimConfig
from qdp.sim.env import AssemblyEnv
from qdp.sim.hand_geometry import _pose_coupled
from qdp.sim.robots import KINOVA_GEN3_PUBLISHED, KINOVA_TCP_GRASP_WIDTH, ROBOTIQ_MASS, get_robot

PUB = {k: v for k, v, _ in KINOVA_GEN3_PUBLISHED}


@pytest.fixture(scope="module")
def sim():
    return AssemblySim(SimConfig(furniture="one_leg", robot="kinova_gen3"))


def test_the_description_is_read_from_the_installed_wheel_without_importing_robosuite(sim):
    assert "robosuite" not in sys.modules
    assert sim.robot.name == "kinova_gen3"
    for el in ("robosuite/models/assets/robots/kinova3", "robotiq_85_gripper"):
        assert el in sim.robot.assets_xml


def test_link_offsets_joint_ranges_and_torques_are_kinovas(sim):
    m = sim.model
    # the chain's offsets, base to the tool interface, against Kinova's published dimensions
    names = ["gen3_shoulder_link", "gen3_HalfArm1_Link", "gen3_HalfArm2_Link", "gen3_forearm_link",
             "gen3_SphericalWrist1_Link", "gen3_SphericalWrist2_Link", "gen3_Bracelet_Link", "gen3_right_hand"]
    offsets = [float(np.abs(m.body(n).pos).max()) for n in names]
    np.testing.assert_allclose(offsets, PUB["link offsets, base to joint 1 .. joint 7 to interface (m)"], atol=1e-4)
    for j, rng in zip(sim.robot.arm_joints, PUB["joint ranges (rad; None = continuous)"]):
        jid = m.joint(j).id
        if rng is None:
            assert not m.jnt_limited[jid], j
        else:
            assert m.jnt_limited[jid] and np.allclose(m.jnt_range[jid], [-rng, rng]), j
    large, small = PUB["joint torque limits, joints 1-4 / 5-7 (N m)"]
    np.testing.assert_allclose(sim.robot.torque_limits, [min(large, 32.0)] * 4 + [min(small, 13.0)] * 3)
    for j, lim in zip(sim.robot.arm_joints, sim.robot.torque_limits):
        assert np.allclose(m.actuator_ctrlrange[m.actuator(f"{j}_motor").id], [-lim, lim])


def test_masses_are_the_published_ones(sim):
    m = sim.model
    adapter = m.body("gen3_robotiq_85_adapter_link").id
    assert m.body_subtreemass[adapter] == pytest.approx(ROBOTIQ_MASS, abs=1e-6)
    assert PUB["Robotiq 2F-85 mass (kg)"] == ROBOTIQ_MASS
    shoulder = m.body("gen3_shoulder_link").id
    moving_arm = m.body_subtreemass[shoulder] - m.body_subtreemass[adapter]
    # the moving links (the base, 1.7 kg in Kinova's URDF, is bolted down) of the published 8.2 kg
    assert 8.2 - 1.9 < moving_arm < 8.2 - 1.5


def test_the_gripper_opens_85_mm_and_its_pads_stay_parallel(sim):
    m, d = sim.model, sim.data
    a, w = sim.robot.width_table
    assert w[0] == pytest.approx(PUB["Robotiq 2F-85 stroke (m)"], abs=0.002) and w[-1] < 0.002
    assert np.all(np.diff(w) < 0)
    pad = m.geom("gen3_left_fingerpad_collision").id
    R0 = None
    for q in (0.0, 0.3, 0.6):
        mujoco.mj_resetData(m, d)
        d.qpos[sim.arm_qpos] = sim.robot.home_qpos
        d.qpos[sim.finger_qpos[0]] = q
        _pose_coupled(sim, q)
        mujoco.mj_kinematics(m, d)
        R = d.geom_xmat[pad].reshape(3, 3)
        R0 = R if R0 is None else R0
        np.testing.assert_allclose(R, R0, atol=1e-9)  # the pad translates, it does not tilt
        assert sim.gripper_width() == pytest.approx(np.interp(q, a, w), abs=1e-9)


def test_the_tool_centre_is_on_the_grippers_axis_50_mm_above_the_fingertips(sim):
    m, d = sim.model, sim.data
    a, w = sim.robot.width_table
    q = float(np.interp(KINOVA_TCP_GRASP_WIDTH, w[::-1], a[::-1]))
    mujoco.mj_resetData(m, d)
    d.qpos[sim.arm_qpos] = sim.robot.home_qpos
    d.qpos[sim.finger_qpos[0]] = q
    _pose_coupled(sim, q)
    mujoco.mj_kinematics(m, d)
    Rt, pt = d.site_xmat[sim.tcp_site].reshape(3, 3), d.site_xpos[sim.tcp_site]
    l = (d.geom_xpos[m.geom("gen3_left_fingerpad_collision").id] - pt) @ Rt
    r = (d.geom_xpos[m.geom("gen3_right_fingerpad_collision").id] - pt) @ Rt
    np.testing.assert_allclose(((l + r) / 2)[:2], 0.0, atol=2e-4)  # on the axis, centred between the pads
    assert abs(l[1] - r[1]) == pytest.approx(KINOVA_TCP_GRASP_WIDTH + 0.002, abs=5e-4)  # close along tool y
    assert abs(l[0] - r[0]) < 1e-6 and abs(l[2] - r[2]) < 1e-6
    # the fingertip boxes (37.5 mm tall) end 50 mm below the tool centre, as the Panda's pads
    tip = m.geom("gen3_left_fingertip_collision").id
    lowest = ((d.geom_xpos[tip] - pt) @ Rt)[2] + np.abs(Rt.T @ d.geom_xmat[tip].reshape(3, 3))[2] @ m.geom_size[tip]
    assert lowest == pytest.approx(sim.robot.pad_below_tcp, abs=5e-4)
    assert sim.robot.pad_below_tcp == get_robot("panda").pad_below_tcp


def test_home_points_the_tool_down_at_the_panda_home_and_has_the_same_spaces():
    panda = AssemblyEnv(furniture="one_leg", randomness="low")
    kinova = AssemblyEnv(furniture="one_leg", randomness="low", robot="kinova_gen3")
    op, _ = panda.reset(seed=0)
    ok, _ = kinova.reset(seed=0)
    np.testing.assert_allclose(ok["robot"]["ee_pos"], op["robot"]["ee_pos"], atol=1e-3)
    np.testing.assert_allclose(quat_to_mat(ok["robot"]["ee_quat"]), quat_to_mat(op["robot"]["ee_quat"]), atol=2e-3)
    assert kinova.action_space == panda.action_space
    assert kinova.observation_space == panda.observation_space
    assert ok["robot"]["gripper_width"][0] == pytest.approx(0.0854, abs=0.001)
    np.testing.assert_allclose(ok["parts"], op["parts"])  # the same scene from the same seed
    panda.close()
    kinova.close()


def test_the_fingers_stay_symmetric_when_one_touches_first():
    """A leg held 8 mm off the tool axis (gravity off, so it stays where it is put) is touched by
    one pad first; the single driver and the linkage's couplings keep both fingers together,
    and the leg ends centred between them."""
    env = AssemblyEnv(furniture="one_leg", randomness="low", robot="kinova_gen3")
    obs, _ = env.reset(seed=0)
    sim, m, d = env.sim, env.sim.model, env.sim.data
    m.opt.gravity[:] = 0.0
    leg = 4
    T = sim.part_poses()[leg]
    grasp = (T @ np.array([0.0, ExpertConfig.grasp_above, 0.0, 1.0]))[:3]
    Rt, pt = d.site_xmat[sim.tcp_site].reshape(3, 3), d.site_xpos[sim.tcp_site].copy()
    T_new = T.copy()
    T_new[:3, 3] += pt + 0.008 * Rt[:, 1] - grasp
    sim.move_part(leg, T_new)
    mujoco.mj_forward(m, d)
    left, right = (m.joint(j).qposadr[0] for j in sim.robot.finger_joints)
    act = rot6d_action(obs["robot"]["ee_pos"], quat_to_mat(obs["robot"]["ee_quat"]), 1.0)
    worst = 0.0
    for _ in range(15):
        obs, *_ = env.step(act)
        worst = max(worst, abs(d.qpos[left] - d.qpos[right]))
    assert worst < 0.01  # rad of driver angle, about 0.6 mm of pad travel
    off = (sim.part_poses()[leg][:3, 3] - d.site_xpos[sim.tcp_site]) @ d.site_xmat[sim.tcp_site].reshape(3, 3)
    assert abs(off[1]) < 0.001
    assert obs["finger_contact"][leg].all()
    assert obs["robot"]["gripper_width"][0] == pytest.approx(2 * sim.spec.parts[leg].half_extents[0], abs=0.002)
    env.close()


def test_the_expert_takes_its_robot_numbers_from_the_spec():
    panda, kinova = get_robot("panda"), get_robot("kinova_gen3")
    assert for_robot(ExpertConfig(), panda) == ExpertConfig()  # the Panda's are the defaults
    k = for_robot(ExpertConfig(), kinova)
    assert k.screw.q7_limit == float("inf")  # joint 7 turns without limit
    assert k.pad_below_tcp == kinova.pad_below_tcp


@pytest.mark.slow
def test_the_expert_assembles_one_leg_on_the_kinova():
    from qdp.expert.policy import ExpertPolicy, random_assembly_order, task_queries
    from qdp.rollout.runner import run_task

    env = AssemblyEnv(furniture="one_leg", randomness="med", robot="kinova_gen3")
    for seed in (0, 1):
        obs, _ = env.reset(seed=seed)
        order = random_assembly_order(env.furniture, np.random.default_rng(seed), parts=obs["parts"])
        res, _ = run_task(env, ExpertPolicy(env.furniture, seed=seed, robot="kinova_gen3"),
                          task_queries(env.furniture, order), seed=seed, order=order, obs=obs)
        assert res.success and not res.sim_unstable, seed
    env.close()


def test_every_command_offers_every_registered_robot():
    from qdp.cli.eval import ROBOT_NAMES
    from qdp.sim.robots import ROBOTS

    assert ROBOT_NAMES == list(ROBOTS)


def test_the_clouds_draw_the_robotiq_fingers_where_the_simulator_has_them(sim):
    """The exported hand (``python -m qdp.sim.hand_geometry --robot kinova_gen3``) with its
    linkage table puts each finger where the simulator's kinematics put it, at any opening."""
    from qdp.perception.hand import gripper_geometry, hand_meshes
    from qdp.sim.hand_geometry import _mesh_arrays

    geo = gripper_geometry("kinova_gen3")
    raw = hand_meshes("kinova_gen3")
    m, d = sim.model, sim.data
    body = m.body(sim.robot.finger_bodies[0]).id
    geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body and m.geom_group[g] <= 2
             and int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_MESH)]
    for q in (0.05, 0.3, 0.55, 0.75):
        mujoco.mj_resetData(m, d)
        d.qpos[sim.arm_qpos] = sim.robot.home_qpos
        d.qpos[sim.finger_qpos[0]] = q
        _pose_coupled(sim, q)
        mujoco.mj_kinematics(m, d)
        Rt, pt = d.site_xmat[sim.tcp_site].reshape(3, 3), d.site_xpos[sim.tcp_site]
        live = np.concatenate([(_mesh_arrays(m, g)[0] @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g] - pt) @ Rt
                               for g in geoms])
        drawn = raw.meshes["left"][0] + geo.finger_offset("left", sim.gripper_width())
        # the file's left finger also holds the pad's box; compare the mesh part's centroid
        np.testing.assert_allclose(drawn[:len(live)].mean(0), live.mean(0), atol=3e-4)


@pytest.mark.parametrize("robot", ["panda", "kinova_gen3"])
def test_each_robots_finger_sweep_is_its_open_fingers_collision_geometry(robot):
    """The expert's grasp keeps other parts out of the area the open fingers sweep: the spec's
    ``finger_sweep`` is that area's reach and half width, measured on the assembled model."""
    from qdp.sim.hand_geometry import _box_mesh, _mesh_arrays

    s = AssemblySim(SimConfig(furniture="one_leg", robot=robot))
    m, d = s.model, s.data
    mujoco.mj_resetData(m, d)
    d.qpos[s.arm_qpos] = s.robot.home_qpos
    if s.robot.width_table is None:
        d.qpos[s.finger_qpos] = s.robot.max_width / 2
    else:
        _pose_coupled(s, 0.0)
    mujoco.mj_kinematics(m, d)
    Rt, pt = d.site_xmat[s.tcp_site].reshape(3, 3), d.site_xpos[s.tcp_site]
    fingers = set()
    for b in range(m.nbody):  # the fingers' common parent (the hand) and every body below it
        k = b
        while k > 0 and k not in [m.body_parentid[m.body(f).id] for f in s.robot.finger_bodies]:
            k = m.body_parentid[k]
        if k > 0:
            fingers.add(b)
    pts = []
    for g in range(m.ngeom):
        if m.geom_bodyid[g] not in fingers or m.geom_contype[g] == 0:
            continue
        t = int(m.geom_type[g])
        if t == int(mujoco.mjtGeom.mjGEOM_MESH):
            V = _mesh_arrays(m, g)[0]
        elif t == int(mujoco.mjtGeom.mjGEOM_BOX):
            V = _box_mesh(m.geom_size[g])[0]
        else:  # capsules: their bounding box
            r, h = m.geom_size[g][:2]
            V = _box_mesh(np.array([r, r, h + r]))[0]
        pts.append((V @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g] - pt) @ Rt)
    P = np.concatenate(pts)
    band = P[P[:, 2] >= P[:, 2].max() - 0.05]
    assert np.abs(band[:, 1]).max() == pytest.approx(s.robot.finger_sweep[0], abs=1.5e-3)
    assert np.abs(band[:, 0]).max() == pytest.approx(s.robot.finger_sweep[1], abs=1.5e-3)


def test_a_wrist_wound_up_by_screw_turns_does_not_drag_the_arm():
    """Joint 7 turns without limit, so three screw turns leave it 6 pi from the posture: the
    controller's null-space pull takes the shortest angle and the arm holds the tool still."""
    env = AssemblyEnv(furniture="one_leg", randomness="low", robot="kinova_gen3")
    obs, _ = env.reset(seed=0)
    sim = env.sim
    q = sim.robot.home_qpos.copy()
    q[6] += 6 * np.pi  # the same hand pose, three turns on
    sim.data.qpos[sim.arm_qpos] = q
    mujoco.mj_forward(sim.model, sim.data)
    hold = rot6d_action(obs["robot"]["ee_pos"], quat_to_mat(obs["robot"]["ee_quat"]), -1.0)
    for _ in range(20):
        obs, *_ = env.step(hold)
    assert np.linalg.norm(obs["robot"]["ee_pos"] - hold[:3]) < 0.002
    np.testing.assert_allclose(obs["robot"]["joint_pos"][:6], sim.robot.home_qpos[:6], atol=0.02)
    env.close()
