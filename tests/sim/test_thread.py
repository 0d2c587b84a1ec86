"""The screw thread: engagement, helical motion at the pitch, holding, misalignment."""

import numpy as np
import pytest

from qdp.assembly.predicates import is_assembled, relative_pose
from qdp.assembly.transforms import rot_x, rot_y, wrap_angle
from qdp.sim.core import AssemblySim, resting_pose
from qdp.sim.randomness import DEFAULT_LAYOUT

LEG, HOLE = 4, 0


@pytest.fixture(scope="module")
def sim():
    return AssemblySim()


def _start(sim, tilt_deg=0.0, yaw=0.2, lift=0.003):
    """Tabletop in the fixture corner, leg4 hovering over hole1 (optionally tilted)."""
    spec = sim.spec
    poses = np.array([resting_pose(spec, i, *DEFAULT_LAYOUT[i]) for i in range(spec.n_parts)])
    poses[0] = sim.stabilize_target
    T = poses[0] @ spec.contacts[HOLE].pose
    T[:3, :3] = T[:3, :3] @ rot_y(yaw) @ rot_x(np.deg2rad(tilt_deg))
    T[2, 3] += spec.thread.engage_height + lift
    poses[LEG] = T
    sim.reset(poses)


def _rel(sim):
    P = sim.part_poses()
    return relative_pose(P[0], P[LEG])


def _turn(sim, torque, turns=None, steps=200):
    """Apply a torque (N m) about world z to the leg; stop at ``turns`` or when seated."""
    body = sim.part_bodies[LEG]
    r = _rel(sim)
    prev = np.arctan2(r[0, 2], r[2, 2])
    total = 0.0
    for _ in range(steps):
        sim.data.xfrc_applied[body, 3:] = [0.0, 0.0, torque]
        sim.control_step()
        r = _rel(sim)
        yaw = np.arctan2(r[0, 2], r[2, 2])
        total += float(wrap_angle(yaw - prev))
        prev = yaw
        if turns is not None and abs(total) >= turns * 2 * np.pi:
            break
        if sim.threads.height_above_seat(sim.data, HOLE) < 1e-4:
            break
    sim.data.xfrc_applied[body] = 0.0
    return total / (2 * np.pi)


def test_aligned_leg_engages_and_descends_one_pitch_per_turn(sim):
    _start(sim)
    for _ in range(5):
        sim.control_step()
    assert sim.threads.engaged[HOLE] == LEG
    y0 = _rel(sim)[1, 3]
    # A torque just above the no-load friction (0.0027 N m with the leg's weight), so the
    # leg, whose thread no longer hides behind a 1e-3 kg m2 armature, turns slowly enough to
    # stop within a tenth of a turn of the first.
    turns = _turn(sim, -0.004, turns=1.0)
    descent = y0 - _rel(sim)[1, 3]
    assert turns == pytest.approx(-1.0, abs=0.1)
    assert descent / abs(turns) == pytest.approx(sim.spec.thread.pitch, rel=0.10)


def test_turning_until_seated_assembles_in_about_1_9_turns(sim):
    _start(sim, lift=0.0005)  # set down gently on the thread entry
    for _ in range(5):
        sim.control_step()
    turns = _turn(sim, -0.02)
    for _ in range(3):
        sim.control_step()
    # 1.9 turns from the thread entry, less up to a quarter turn where the thread's phase
    # caught the square leg aligned with the tabletop's edges.
    assert sim.spec.thread.turns_to_seat - 0.3 <= abs(turns) <= sim.spec.thread.turns_to_seat + 0.05
    assert is_assembled(sim.spec, sim.scene_state(), LEG, HOLE)
    assert sim.assembled_pairs() == {LEG: HOLE}


def test_pulling_straight_up_does_not_extract(sim):
    _start(sim)
    for _ in range(5):
        sim.control_step()
    y0 = _rel(sim)[1, 3]
    body_leg, body_top = sim.part_bodies[LEG], sim.part_bodies[0]
    for _ in range(20):  # 5 N pull apart for 2 s
        sim.data.xfrc_applied[body_leg, :3] = [0, 0, 5.0]
        sim.data.xfrc_applied[body_top, :3] = [0, 0, -5.0]
        sim.control_step()
    sim.data.xfrc_applied[:] = 0
    assert sim.threads.engaged[HOLE] == LEG
    assert abs(_rel(sim)[1, 3] - y0) < 0.002


def test_leg_tilted_25_degrees_does_not_engage(sim):
    _start(sim, tilt_deg=25.0, lift=0.0)
    for _ in range(20):
        sim.control_step()
    assert sim.threads.engaged[HOLE] == -1
    # With nothing holding it the tilted leg falls over instead of seating.
    assert sim.part_poses()[LEG][2, 1] < np.cos(np.deg2rad(25.0))


def test_engaged_state_survives_save_and_restore(sim):
    _start(sim)
    for _ in range(5):
        sim.control_step()
    _turn(sim, -0.02, turns=0.5)
    state = sim.get_state()
    rel = _rel(sim)
    _start(sim)  # something else in between
    sim.set_state(state)
    assert sim.threads.engaged[HOLE] == LEG
    assert np.allclose(_rel(sim), rel, atol=1e-9)
    # and the leg is still threaded: turning continues to seat it
    _turn(sim, -0.02)
    for _ in range(3):
        sim.control_step()
    assert sim.assembled_pairs() == {LEG: HOLE}
