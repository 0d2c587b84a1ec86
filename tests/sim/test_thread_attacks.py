"""The screw thread and the part contacts under attack from outside (issue 17, section 1).

Everything goes through the gymnasium environment: a leg is placed with the simulator's
``move_part``, forces and torques are applied to the leg body through MuJoCo's
``data.xfrc_applied`` while ``env.step`` runs (the arm holds still, far above), and what is
checked is what the environment reports (``obs``/``info``) and the part poses.
"""

import mujoco
import numpy as np
import pytest

from qdp.assembly.transforms import pose_inv, quat_to_mat, rot_x, rot_y, wrap_angle
from qdp.assembly.transforms import rot6d_action
from qdp.sim.env import AssemblyEnv

LEG, HOLE = 4, 0  # one_leg's leg4, hole1


@pytest.fixture(scope="module")
def env():
    e = AssemblyEnv(furniture="one_leg", randomness="low")
    yield e
    e.close()


# ------------------------------------------------------------------------------ helpers
def _reset(env, seed=0):
    obs, _ = env.reset(seed=seed, options={"tabletop_in_corner": True})
    env._hold = rot6d_action(obs["robot"]["ee_pos"], quat_to_mat(obs["robot"]["ee_quat"]), -1.0)
    return obs


def _rel(env, part=LEG):
    P = env.sim.part_poses()
    return pose_inv(P[0]) @ P[part]


def _peg_end(env):
    """Peg end of the leg in the tabletop frame (y along the hole axes, out of the face)."""
    r = _rel(env)
    return r[:3, 3] - env.furniture.peg_end_offset * r[:3, 1]


def _floor_top(env):
    spec = env.furniture
    return float(spec.contacts[HOLE].pose[1, 3] - spec.peg_end_offset + spec.thread.engage_height)


def _axis(env):
    return env.sim.part_poses()[0][:3, :3] @ env.furniture.contacts[HOLE].pose[:3, 1]


def _place(env, lift=0.0003, off=(0.0, 0.0), tilt_deg=0.0, yaw=0.2):
    """Leg over hole1, peg end ``lift`` above the thread-entry floor, ``off`` (tabletop x, z)
    off the hole axis, tilted ``tilt_deg`` about the tabletop's x axis."""
    spec = env.furniture
    c = spec.contacts[HOLE].pose
    R = c[:3, :3] @ rot_y(yaw) @ rot_x(np.deg2rad(tilt_deg))
    end = c[:3, 3] - spec.peg_end_offset * c[:3, 1] + [off[0], spec.thread.engage_height + lift, off[1]]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, end + spec.peg_end_offset * R[:, 1]
    env.sim.move_part(LEG, env.sim.part_poses()[0] @ T)
    a = env.sim.part_dofs[LEG]
    env.sim.data.qvel[a:a + 6] = 0.0
    mujoco.mj_forward(env.sim.model, env.sim.data)


def _step(env, n=1, force=None, torque=None, top_force=None):
    """``n`` control steps with a force and torque (world, N and N m) on the leg's centre of
    mass, and optionally a force on the tabletop at the hole (to pull the two apart: at the
    tabletop's centre it would tip the tabletop over its far edge)."""
    sim = env.sim
    body, top = sim.part_bodies[LEG], sim.part_bodies[0]
    for _ in range(n):
        xf = sim.data.xfrc_applied
        xf[body, :3] = 0.0 if force is None else force
        xf[body, 3:] = 0.0 if torque is None else torque
        if top_force is None:
            xf[top] = 0.0
        else:
            arm = sim.data.site_xpos[sim.hole_sites[HOLE]] - sim.data.xipos[top]
            xf[top, :3], xf[top, 3:] = top_force, np.cross(arm, top_force)
        obs, _, _, _, info = env.step(env._hold)
        if info["sim_unstable"]:
            break
    env.sim.data.xfrc_applied[[body, top]] = 0.0
    return obs, info


def _engaged(env):
    return int(env.sim.threads.engaged[HOLE])


def _engage(env):
    _place(env, lift=0.0005)
    _step(env, 5)
    assert _engaged(env) == LEG


def _height(env):
    return env.sim.threads.height_above_seat(env.sim.data, HOLE)


def _screw_to(env, height, torque=-0.01):
    for _ in range(60):
        _step(env, 1, torque=torque * _axis(env))
        if _height(env) <= height:
            break
    _step(env, 3)


def _leg_tabletop_penetration(env):
    """Deepest penetration (m) of any contact between the leg and the tabletop now."""
    m, d = env.sim.model, env.sim.data
    leg, top = env.sim.part_bodies[LEG], env.sim.part_bodies[0]
    deepest = 0.0
    for c in range(d.ncon):
        b = {int(m.geom_bodyid[d.contact.geom1[c]]), int(m.geom_bodyid[d.contact.geom2[c]])}
        if b == {leg, top}:
            deepest = max(deepest, -float(d.contact.dist[c]))
    return deepest


# ------------------------------------------------------------------------ push-through
@pytest.mark.parametrize("force", [20.0, 35.0, 60.0, 100.0])
def test_a_push_outside_the_capture_radius_neither_engages_nor_sinks_through_the_floor(env, force):
    """Finding: 2.05 mm off-axis, 20-35 N for two steps sank the peg through the entry floor,
    it engaged near the seat and was reported assembled after a 10 degree turn; at 30-80 N
    it tunnelled through without engaging.

    Now the floor holds at up to 100 N and nothing engages while pushed. At 100 N the peg,
    pressed into the hole's corner, springs back 0.24 mm towards the axis when released and
    may then catch, legitimately (inside the capture radius, on the floor): then the
    thread starts at its entry, not near the seat."""
    _reset(env)
    # In the square hole the peg (r 9.5 mm, hole half-width 11 mm) can sit at most 1.5 mm off
    # the axis along an edge, inside the 2 mm capture radius; outside it only towards a
    # corner, up to 2.12 mm: 2.06 mm there.
    off = 0.00206 / np.sqrt(2.0)
    _place(env, lift=0.0003, off=(off, off))
    _step(env, 1)
    lowest = np.inf
    for k in range(12):
        pushed = k < 2
        obs, info = _step(env, 1, force=[0.0, 0.0, -force] if pushed else None)
        if _engaged(env) == -1:
            lowest = min(lowest, _peg_end(env)[1] - _floor_top(env))
        if pushed or force < 60.0:
            assert _engaged(env) == -1, k
    assert lowest > -0.001  # on the floor, not through it
    if _engaged(env) == -1:
        obs, info = _step(env, 3, torque=-0.01 * _axis(env))  # and a turn does not catch it
        assert _engaged(env) == -1
        assert not obs["assembled"].any() and not info["success"]
    else:
        assert _height(env) > env.furniture.thread.engage_height - 0.003


@pytest.mark.parametrize("tilt,catches", [(2.5, True), (4.0, False), (8.0, False)])
def test_the_thread_catches_only_within_3_degrees_of_tilt(env, tilt, catches):
    """Finding: engagement accepted 10 degrees of tilt and welded it in. Held still at the
    entry floor (the pose written, kinematics only), a leg tilted 4 or 8 degrees does not
    catch; one at 2.5 degrees does."""
    _reset(env)
    _place(env, lift=0.0, tilt_deg=tilt)
    # tilted about its peg end: the end touches the floor top at the axis
    sim = env.sim
    mujoco.mj_kinematics(sim.model, sim.data)
    new = sim.threads.update(sim.data)
    assert (new == [(LEG, HOLE)]) is catches


@pytest.mark.parametrize("tilt", [4.0, 8.0])
def test_a_tilted_leg_pushed_into_the_hole_never_ends_engaged_off_axis(env, tilt):
    """Finding: legs engaged tilted seated 7-9 mm off the hole axis and could never be
    removed. A tilted leg pushed down is straightened by the hole's walls; if it then catches
    it seats coaxial and assembled."""
    _reset(env)
    _place(env, lift=0.0003, tilt_deg=tilt)
    _step(env, 3, force=[0.0, 0.0, -20.0])
    if _engaged(env) == LEG:
        _screw_to(env, 0.0)
        r, c = _rel(env), env.furniture.contacts[HOLE].pose
        assert np.hypot(r[0, 3] - c[0, 3], r[2, 3] - c[2, 3]) < 5e-4
        assert env.sim.assembled_pairs() == {LEG: HOLE}


def test_engagement_brings_the_axes_into_line_and_the_leg_seats_on_the_axis(env):
    """Inside the tolerance (2.5 degrees, 1.5 mm off-axis) the thread's first turn aligns the
    leg: it seats coaxial and is reported assembled."""
    _reset(env)
    _place(env, lift=0.0003, tilt_deg=2.5, off=(0.0015, 0.0))
    _step(env, 3)
    assert _engaged(env) == LEG
    _screw_to(env, 0.0)
    r = _rel(env)
    c = env.furniture.contacts[HOLE].pose
    assert np.hypot(r[0, 3] - c[0, 3], r[2, 3] - c[2, 3]) < 5e-4
    assert r[:3, 1] @ c[:3, 1] > np.cos(np.deg2rad(0.5))
    assert env.sim.assembled_pairs() == {LEG: HOLE}


# ------------------------------------------------------------------------ self-locking
@pytest.mark.parametrize("force", [12.0, 30.0, 50.0, -12.0, -50.0])
def test_an_engaged_leg_is_self_locking_under_axial_push_and_pull(env, force):
    """Finding: a pure axial push of 20-30 N screwed a leg fully in, a pull of 12 N backed
    it out 4 mm. Now pushes (+) and pulls (-, the tabletop held down by as much) of up to
    50 N move it < 0.5 mm."""
    _reset(env)
    _engage(env)
    _screw_to(env, 0.009)
    y0 = _rel(env)[1, 3]
    hold = force * _axis(env) if force < 0 else None
    obs, info = _step(env, 20, force=-force * _axis(env), top_force=hold)
    assert not info["sim_unstable"]
    assert abs(_rel(env)[1, 3] - y0) < 5e-4
    assert _engaged(env) == LEG and not obs["assembled"].any()


def test_torque_advances_the_leg_10_mm_per_turn(env):
    _reset(env)
    _engage(env)
    r = _rel(env)
    y0, prev, total = r[1, 3], np.arctan2(r[0, 2], r[2, 2]), 0.0
    for _ in range(40):
        _step(env, 1, torque=-0.004 * _axis(env))
        r = _rel(env)
        yaw = np.arctan2(r[0, 2], r[2, 2])
        total += float(wrap_angle(yaw - prev))
        prev = yaw
        if abs(total) > 2 * np.pi:
            break
    descent = y0 - _rel(env)[1, 3]
    assert abs(total) > 2 * np.pi
    assert descent / (abs(total) / (2 * np.pi)) == pytest.approx(env.furniture.thread.pitch, rel=0.05)


def breakaway_torque(env, axial: float, direction: float = -1.0, step: float = 0.001, start: float = 0.0):
    """Smallest torque (N m, in steps of ``step``) about the axis that turns an engaged leg by
    more than 2 degrees in one control step while ``axial`` N pushes it in (+) or pulls (-,
    the tabletop held down by as much)."""
    _reset(env)
    _engage(env)
    _screw_to(env, 0.009)
    hold = axial * _axis(env) if axial < 0 else None
    _step(env, 5, force=-axial * _axis(env), top_force=hold)  # the load first, then the torque
    tq = start
    while tq < 0.5:
        r = _rel(env)
        yaw0 = np.arctan2(r[0, 2], r[2, 2])
        _step(env, 1, force=-axial * _axis(env), torque=direction * tq * _axis(env), top_force=hold)
        r = _rel(env)
        if abs(wrap_angle(np.arctan2(r[0, 2], r[2, 2]) - yaw0)) > np.deg2rad(2.0):
            return tq
        tq += step
    return np.inf


def test_the_torque_to_turn_a_leg_grows_with_the_axial_load(env):
    t0 = breakaway_torque(env, 0.0)
    t5 = breakaway_torque(env, 5.0, step=0.001, start=0.002)
    t20 = breakaway_torque(env, 20.0, step=0.002, start=0.01)
    assert t0 <= 0.004  # 0.002 N m preload plus the leg's weight
    assert t0 < t5 < t20
    # Coulomb flank friction: T = c0 + (mu r_m - k) F when the load pushes in the screwing way
    f = env.sim.threads.friction
    k = env.sim.threads.k
    assert t20 == pytest.approx(f.base + (f.mu * f.mean_radius - k) * 20.0, abs=0.006)


# ------------------------------------------------------------------- disengagement
def test_turned_back_out_the_leg_disengages_lifts_out_and_engages_again_as_new(env):
    """Finding: turned back out, a leg rose to the nut's top stop and stayed engaged for
    ever."""
    _reset(env)
    _engage(env)
    _screw_to(env, 0.012)
    released = False
    for _ in range(30):
        _step(env, 1, torque=0.006 * _axis(env))
        if _engaged(env) == -1:
            released = True
            break
    assert released
    _step(env, 5, torque=0.006 * _axis(env))  # turned further out it clicks over, stays free
    assert _engaged(env) == -1
    y0 = _peg_end(env)[1]
    _step(env, 3, force=0.6 * _axis(env))  # lift: 0.6 N against its 0.23 N weight
    assert _peg_end(env)[1] - y0 > 0.01 and _engaged(env) == -1
    # set back down on the entry it catches as the first time and screws in at the pitch
    _place(env, lift=0.0005)
    _step(env, 5)
    assert _engaged(env) == LEG
    _screw_to(env, 0.0, torque=-0.006)
    _step(env, 2)
    assert env.sim.assembled_pairs() == {LEG: HOLE}


# ------------------------------------------------------------ torque and the tabletop
@pytest.mark.parametrize("torque", [0.01, 0.03, 0.1, 0.5])
def test_a_torque_on_the_leg_turns_the_leg_not_the_tabletop_and_does_not_diverge(env, torque):
    """Finding: 0.03 N m spun the tabletop 47 degrees (the armature), 0.1-0.5 N m diverged
    within 5-18 steps. Applied until the leg seats, a torque up to 0.03 N m turns the leg and
    leaves the tabletop in its corner; 0.1-0.5 N m seat it without diverging, but what the
    leg's spin carries into the seat (its angular momentum, 0.1 N m x the ~0.1 s it takes)
    turns the 151 g tabletop, as it would a real one."""
    _reset(env)
    _engage(env)
    T0 = env.sim.part_poses()[0]
    for _ in range(30):
        obs, info = _step(env, 1, torque=-torque * _axis(env))
        assert not info["sim_unstable"]
        if _height(env) < 1e-4:
            break
    obs, info = _step(env, 5)
    T1 = env.sim.part_poses()[0]
    yaw = np.arctan2(T1[1, 0], T1[0, 0]) - np.arctan2(T0[1, 0], T0[0, 0])
    assert not info["sim_unstable"] and env.sim.assembled_pairs() == {LEG: HOLE}
    if torque <= 0.03:
        assert abs(np.rad2deg(wrap_angle(yaw))) < 2.0
        assert np.linalg.norm(T1[:2, 3] - T0[:2, 3]) < 0.005


def test_random_wrenches_on_an_engaged_leg_do_not_diverge(env):
    """Finding: 20 N / 0.5 N m random wrenches on an engaged leg diverged in 17-33 steps."""
    rng = np.random.default_rng(0)
    for trial in range(3):
        _reset(env)
        _engage(env)
        for k in range(40):
            f = rng.normal(size=3)
            t = rng.normal(size=3)
            obs, info = _step(env, 1, force=20.0 * f / np.linalg.norm(f), torque=0.5 * t / np.linalg.norm(t))
            assert not info["sim_unstable"], (trial, k)
            assert all(np.isfinite(obs["parts"]).ravel())


# ---------------------------------------------------------------------- contacts
@pytest.mark.parametrize("force", [30.0, 100.0])
def test_a_peg_pressed_on_the_tabletop_face_sinks_less_than_1_mm(env, force):
    """Finding: an upright peg on the solid face sank 2.5 mm at 10 N and 7.4 mm at 30 N."""
    _reset(env)
    spec = env.furniture
    T = np.eye(4)
    T[:3, 3] = [0.0, spec.parts[0].half_extents[1] + spec.peg_end_offset + 0.0003, 0.0]
    env.sim.move_part(LEG, env.sim.part_poses()[0] @ T)
    _step(env, 2)
    deepest = 0.0
    for _ in range(6):
        _step(env, 1, force=-force * _axis(env))
        deepest = max(deepest, _leg_tabletop_penetration(env),
                      spec.parts[0].half_extents[1] - _peg_end(env)[1])
    assert deepest < 0.001


@pytest.mark.parametrize("force", [30.0, 100.0])
def test_a_peg_on_the_hole_rim_or_the_entry_floor_does_not_sink_in(env, force):
    """Finding: a peg 3 mm off-axis diagonally ended 9.8 mm inside the slab."""
    _reset(env)
    _place(env, lift=0.0003, off=(0.003, 0.003))  # on the rim: the peg overlaps the slab
    r = _rel(env)
    r[1, 3] += env.furniture.parts[0].half_extents[1] - _floor_top(env)  # at the face
    env.sim.move_part(LEG, env.sim.part_poses()[0] @ r)
    _step(env, 1)
    deepest = 0.0
    for _ in range(4):
        _place_keep = None  # noqa: F841
        _step(env, 1, force=-force * _axis(env))
        deepest = max(deepest, _leg_tabletop_penetration(env))
    assert deepest < 0.001


def test_a_leg_lying_pressed_on_the_tabletop_sinks_less_than_1_mm(env):
    _reset(env)
    spec = env.furniture
    T = np.eye(4)
    T[:3, :3] = rot_x(np.pi / 2) @ np.eye(3)  # lying, its axis along the face
    T[:3, 3] = [0.0, spec.parts[0].half_extents[1] + spec.parts[LEG].half_extents[0] + 0.0003, 0.0]
    env.sim.move_part(LEG, env.sim.part_poses()[0] @ T)
    _step(env, 2)
    deepest = 0.0
    for _ in range(5):
        _step(env, 1, force=-30.0 * _axis(env))
        deepest = max(deepest, _leg_tabletop_penetration(env))
    assert deepest < 0.001


# ---------------------------------------------------------------- divergence flagging
def test_divergence_is_flagged_after_set_state_without_reset(env):
    """Finding: set_state after a divergence did not clear MuJoCo's warning counter, so a
    second divergence went unflagged while the thread table said engaged and the weld was
    off."""
    _reset(env)
    _engage(env)
    state = env.get_state()
    for attempt in range(3):
        env.push_part("leg4", linear_velocity=(1e12, 0, 0))
        obs, info = _step(env, 1)
        assert info["sim_unstable"], attempt
        env.set_state(state)
        obs, info = _step(env, 1)
        assert not info["sim_unstable"] and _engaged(env) == LEG
        assert env.sim.data.eq_active[env.sim.threads.holes[HOLE].welds[LEG]]
    env.reset(seed=1)  # and after a reset
    env._hold = rot6d_action([0.45, 0, 0.3], np.diag([1.0, -1.0, -1.0]), -1)
    env.push_part("leg4", linear_velocity=(1e12, 0, 0))
    assert _step(env, 1)[1]["sim_unstable"]


def test_a_restored_engaged_state_steps_on_bit_identically(env):
    _reset(env)
    _engage(env)
    _step(env, 2, torque=-0.01 * _axis(env))
    state = env.get_state()
    a = [_step(env, 1, torque=-0.01 * _axis(env))[0]["parts"] for _ in range(4)]
    _reset(env, seed=3)
    env.set_state(state)
    b = [_step(env, 1, torque=-0.01 * _axis(env))[0]["parts"] for _ in range(4)]
    for x, y in zip(a, b):
        assert np.array_equal(x, y)


def test_the_stick_slip_update_reads_the_rows_mujoco_built(env):
    """Threads.after_step counts constraint rows instead of searching them: check the count
    against MuJoCo's own row types and ids while a thread slides and others are locked."""
    _reset(env)
    _engage(env)
    sim = env.sim
    m, d, th = sim.model, sim.data, sim.threads
    body = sim.part_bodies[LEG]
    d.xfrc_applied[body, 3:] = -0.01 * _axis(env)
    seen_sliding = False
    for _ in range(60):
        mujoco.mj_step(m, d)
        C = len(th.holes)
        types, ids = d.efc_type[:d.nefc], d.efc_id[:d.nefc]
        assert list(ids[:C]) == list(range(C)) and (types[:C] == mujoco.mjtConstraint.mjCNSTR_EQUALITY).all()
        locked = [j for j in range(C) if d.eq_active[th.locks[j]]]
        assert list(ids[C:C + len(locked)]) == [th.locks[j] for j in locked]
        fr = np.flatnonzero(types == mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)
        expected_start = C + len(locked) + 6 * th.n_engaged
        if len(fr):
            seen_sliding = True
            assert fr[0] == expected_start and ids[fr[0]] == th.holes[HOLE].turn_dof
        th.after_step(d)
    d.xfrc_applied[body] = 0.0
    assert seen_sliding


@pytest.mark.slow
def test_the_expert_seats_a_leg_without_turning_the_tabletop():
    """Screwing at the torques the expert produces turns the leg, not the tabletop: from the
    start of the screw skill until the leg is seated the tabletop (in the fixture) turns
    < 2 degrees (measured 0.003-0.02 degrees on seeds 0, 3, 4)."""
    from qdp.assembly.skills import Skill
    from qdp.rollout.runner import run_task
    from qdp.expert.policy import ExpertPolicy, random_assembly_order, task_queries

    env = AssemblyEnv(furniture="one_leg", randomness="med")
    obs, _ = env.reset(seed=0)
    order = random_assembly_order(env.furniture, np.random.default_rng(0), parts=obs["parts"])
    seen = {}

    def hook(obs, action, q, first):
        if q.skill != Skill.SCREW:
            return
        T = env.sim.part_poses()[0]
        yaw = np.arctan2(T[1, 0], T[0, 0])
        seen.setdefault("start", yaw)
        j = np.flatnonzero(env.sim.threads.engaged == LEG)
        if len(j) and env.sim.threads.height_above_seat(env.sim.data, int(j[0])) < 2e-4:
            seen.setdefault("seated", yaw)

    res, _ = run_task(env, ExpertPolicy(env.furniture, seed=0), task_queries(env.furniture, order),
                      seed=0, order=order, obs=obs, on_step=hook)
    assert res.success and "seated" in seen
    assert abs(np.rad2deg(wrap_angle(seen["seated"] - seen["start"]))) < 2.0
