"""KortexArm against the fake Kortex API (qdp.robot.kortex_fake): the calls, their messages and the
conversions of the feedback. No arm: what needs one is listed in qdp.robot.kinova's docstring."""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import pytest

from qdp.assembly.transforms import quat_to_mat, rot_z
from qdp.common.errors import SafeStop
from qdp.robot.base import Arm, ArmError, ToolCommand
from qdp.robot.kinova import (KortexArm, kortex_euler_to_mat, load_kortex_api, mat_to_kortex_euler,
                              wrap_deg_to_rad)
from qdp.robot.kortex_fake import (ENUMS, FakeGen3, Feedback, KServerException, fake_kortex_api,
                                   fake_kortex_modules)


class Clock:
    """A manual clock for the fake arm's integration (s)."""

    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


@pytest.fixture
def clock():
    return Clock()


@pytest.fixture
def robot(clock):
    return FakeGen3(clock=clock)


@pytest.fixture
def arm(robot):
    a = KortexArm(api=fake_kortex_api(robot))
    yield a
    a.close()


def _sent(robot, name):
    return [arg for n, arg in robot.calls if n == name]


def _hold(arm, grip=-1.0, dpos=(0, 0, 0), R=None):
    s = arm.state()
    return ToolCommand(s.tool_pos + np.asarray(dpos, float), quat_to_mat(s.tool_quat) if R is None else R, grip)


# ---------------------------------------------------------------- import and connection

def test_missing_kortex_api_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "kortex_api", None)  # import kortex_api -> ImportError
    with pytest.raises(ImportError) as e:
        KortexArm()
    msg = str(e.value)
    assert "kortex_api-2.6.0.post3-py3-none-any.whl" in msg and "Kinovarobotics/kortex" in msg
    assert "not on the package index" in msg and "pip install" in msg


def test_real_import_path_over_the_fake_modules(monkeypatch, robot):
    for name, mod in fake_kortex_modules(robot).items():
        monkeypatch.setitem(sys.modules, name, mod)
    api = load_kortex_api()
    assert api.Base_pb2 is sys.modules["kortex_api.autogen.messages.Base_pb2"]
    assert api.BaseClient is sys.modules["kortex_api.autogen.client_stubs.BaseClientRpc"].BaseClient
    import collections
    assert hasattr(collections, "MutableMapping")  # protobuf 3's aliases, restored for Python >= 3.10
    with KortexArm(ip="10.0.0.7", username="op", password="pw") as arm:
        assert isinstance(arm, Arm) and arm.realtime
        connect, session, mode = robot.calls[0], robot.calls[1], robot.calls[2]
        assert connect == ("TCPTransport.connect", ("10.0.0.7", 10000))
        assert session[0] == "SessionManager.CreateSession"
        assert (session[1].username, session[1].password) == ("op", "pw")
        assert session[1].connection_inactivity_timeout > 0
        assert mode[0] == "Base.SetServoingMode" and mode[1].servoing_mode == ENUMS["SINGLE_LEVEL_SERVOING"]
    assert robot.names()[-3:] == ["Base.Stop", "SessionManager.CloseSession", "TCPTransport.disconnect"]
    assert not robot.session and not robot.connected


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="max_linear_speed"):
        KortexArm(max_linear_speed=1.0, api=fake_kortex_api())
    with pytest.raises(ValueError, match="closed_position"):
        KortexArm(closed_position=1.5, api=fake_kortex_api())


# ---------------------------------------------------------------- the twist

def test_twist_points_at_the_target_in_the_base_frame(arm, robot):
    arm.command(_hold(arm, dpos=(0.01, -0.004, 0.0)))
    tc = _sent(robot, "Base.SendTwistCommand")[-1]
    assert tc.reference_frame == ENUMS["CARTESIAN_REFERENCE_FRAME_BASE"] and tc.duration == 0
    # gain 5 /s: 5 * (0.01, -0.004, 0) m/s, under the 0.1 m/s cap; no rotation error
    np.testing.assert_allclose([tc.twist.linear_x, tc.twist.linear_y, tc.twist.linear_z], [0.05, -0.02, 0.0], atol=1e-9)
    np.testing.assert_allclose([tc.twist.angular_x, tc.twist.angular_y, tc.twist.angular_z], 0.0, atol=1e-6)


def test_twist_is_capped_keeping_its_direction(arm, robot):
    s = arm.state()
    R = quat_to_mat(s.tool_quat)
    # 1 m away along (3, -4, 0)/5, and 20 deg about the base z axis (positive, counter-clockwise)
    arm.command(ToolCommand(s.tool_pos + np.array([0.6, -0.8, 0.0]), rot_z(math.radians(20)) @ R, -1.0))
    tw = _sent(robot, "Base.SendTwistCommand")[-1].twist
    lin = np.array([tw.linear_x, tw.linear_y, tw.linear_z])
    ang = np.array([tw.angular_x, tw.angular_y, tw.angular_z])
    np.testing.assert_allclose(lin, [0.06, -0.08, 0.0], atol=1e-9)  # |v| = 0.1 m/s
    np.testing.assert_allclose(ang, [0.0, 0.0, 30.0], atol=1e-6)     # 5 * 20 = 100 deg/s -> 30 deg/s about +z
    arm2 = KortexArm(api=fake_kortex_api(FakeGen3()), max_linear_speed=0.02, max_angular_speed=5.0)
    arm2.command(ToolCommand(s.tool_pos + [0, 0, -1.0], rot_z(math.radians(-20)) @ R, -1.0))
    tw = arm2.api.robot.calls[-2][1].twist
    np.testing.assert_allclose([tw.linear_z, tw.angular_z], [-0.02, -5.0], atol=1e-9)
    arm2.close()


def test_streaming_converges_on_the_fake(arm, robot, clock):
    s0 = arm.state()
    target_R = rot_z(math.radians(15)) @ quat_to_mat(s0.tool_quat)
    target = ToolCommand(s0.tool_pos + np.array([0.03, 0.02, -0.01]), target_R, -1.0)
    for _ in range(40):  # 4 s at 10 Hz
        arm.command(target)
        clock.t += 0.1
    s = arm.state()
    assert np.linalg.norm(s.tool_pos - target.pos) < 1e-3
    err = quat_to_mat(s.tool_quat) @ target_R.T
    assert math.degrees(math.acos(np.clip((np.trace(err) - 1) / 2, -1, 1))) < 0.5


# ---------------------------------------------------------------- the gripper

def test_gripper_command_only_on_change(arm, robot):
    for g in (1.0, 0.7, 1.0, -1.0, 0.0, -0.3, 1.0):
        arm.command(_hold(arm, grip=g))
    gcs = _sent(robot, "Base.SendGripperCommand")
    assert [gc.gripper.finger[0].value for gc in gcs] == [1.0, 0.0, 1.0]
    assert all(gc.mode == ENUMS["GRIPPER_POSITION"] for gc in gcs)
    assert all(len(gc.gripper.finger) == 1 and gc.gripper.finger[0].finger_identifier == 1 for gc in gcs)
    assert len(_sent(robot, "Base.SendTwistCommand")) == 7


def test_first_command_sends_the_grip_and_closed_position_is_configurable(robot):
    with KortexArm(api=fake_kortex_api(robot), closed_position=0.8) as arm:
        arm.command(_hold(arm, grip=-1.0))
        arm.command(_hold(arm, grip=1.0))
    assert [gc.gripper.finger[0].value for gc in _sent(robot, "Base.SendGripperCommand")] == [0.0, 0.8]


# ---------------------------------------------------------------- the state

def _feedback(joints_deg, joint_vel_deg, euler_deg, gripper_pct, twist=(0, 0, 0, 0, 0, 0)):
    fb = Feedback()
    b = fb.base
    b.tool_pose_x, b.tool_pose_y, b.tool_pose_z = 0.5, -0.1, 0.25
    b.tool_pose_theta_x, b.tool_pose_theta_y, b.tool_pose_theta_z = (float(v) for v in euler_deg)
    (b.tool_twist_linear_x, b.tool_twist_linear_y, b.tool_twist_linear_z,
     b.tool_twist_angular_x, b.tool_twist_angular_y, b.tool_twist_angular_z) = (float(v) for v in twist)
    for p, v in zip(joints_deg, joint_vel_deg):
        fb.actuators.add(position=float(p), velocity=float(v))
    fb.interconnect.gripper_feedback.motor.add(position=float(gripper_pct))
    return fb


def test_state_conversion_against_hand_values(arm, robot, monkeypatch):
    fb = _feedback([0, 90, 180, 270, 359, 45, 330], [10, -20, 0, 0, 0, 0, 180], (90, 0, 90), 40.0,
                   twist=(0.01, 0, -0.02, 0, 90, 0))
    monkeypatch.setattr(robot, "feedback", lambda: fb)
    t0 = time.monotonic()
    s = arm.state()
    assert t0 <= s.time <= time.monotonic()
    d = math.pi / 180
    np.testing.assert_allclose(s.joint_pos, [0, math.pi / 2, math.pi, -math.pi / 2, -d, math.pi / 4, -30 * d], atol=1e-12)
    np.testing.assert_allclose(s.joint_vel, [10 * d, -20 * d, 0, 0, 0, 0, math.pi], atol=1e-12)
    np.testing.assert_allclose(s.tool_pos, [0.5, -0.1, 0.25])
    # extrinsic XYZ: R = Rz(90) Rx(90): q = qz * qx = (c, 0, 0, s)(c, s, 0, 0) = (1/2, 1/2, 1/2, 1/2)
    np.testing.assert_allclose(s.tool_quat, [0.5, 0.5, 0.5, 0.5], atol=1e-12)
    np.testing.assert_allclose(s.tool_vel, [0.01, 0, -0.02, 0, math.pi / 2, 0], atol=1e-12)
    assert s.gripper_width == pytest.approx(0.085 * 0.6)


@pytest.mark.parametrize("euler,quat", [((90, 0, 0), (math.sqrt(.5), math.sqrt(.5), 0, 0)),
                                        ((0, 0, 90), (math.sqrt(.5), 0, 0, math.sqrt(.5))),
                                        ((0, -90, 0), (math.sqrt(.5), 0, -math.sqrt(.5), 0)),
                                        ((180, 0, 0), (0, 1, 0, 0))])
def test_single_axis_euler(arm, robot, monkeypatch, euler, quat):
    monkeypatch.setattr(robot, "feedback", lambda: _feedback([0] * 7, [0] * 7, euler, 0.0))
    s = arm.state()
    q = s.tool_quat * np.sign(s.tool_quat[np.argmax(np.abs(s.tool_quat))])
    q0 = np.asarray(quat) * np.sign(np.asarray(quat)[np.argmax(np.abs(quat))])
    np.testing.assert_allclose(q, q0, atol=1e-12)
    assert s.gripper_width == pytest.approx(0.085)


def test_euler_round_trip_and_wrap():
    rng = np.random.default_rng(0)
    for _ in range(50):
        e = rng.uniform([-179, -89, -179], [179, 89, 179])
        np.testing.assert_allclose(mat_to_kortex_euler(kortex_euler_to_mat(e)), e, atol=1e-9)
    np.testing.assert_allclose(wrap_deg_to_rad([180, 540, -180, 0, 360, 181]),
                               [math.pi, math.pi, math.pi, 0, 0, -179 * math.pi / 180], atol=1e-12)


def test_wrong_arm_or_missing_gripper_is_an_arm_error(arm, robot, monkeypatch):
    monkeypatch.setattr(robot, "feedback", lambda: _feedback([0] * 6, [0] * 6, (0, 0, 0), 0.0))
    with pytest.raises(ArmError, match="6 actuators"):
        arm.state()
    fb = _feedback([0] * 7, [0] * 7, (0, 0, 0), 0.0)
    del fb.interconnect.gripper_feedback.motor[:]
    monkeypatch.setattr(robot, "feedback", lambda: fb)
    with pytest.raises(ArmError, match="no gripper"):
        arm.state()


# ---------------------------------------------------------------- stop and faults

def test_stop_sends_stop_and_never_the_gripper(arm, robot, clock):
    arm.command(_hold(arm, grip=1.0, dpos=(0.05, 0, 0)))
    n_grip = len(_sent(robot, "Base.SendGripperCommand"))
    clock.t += 0.1
    arm.stop()
    assert robot.names()[-1] == "Base.Stop"
    assert len(_sent(robot, "Base.SendGripperCommand")) == n_grip
    p = arm.state().tool_pos
    clock.t += 1.0
    np.testing.assert_allclose(arm.state().tool_pos, p)  # holds: zero twist
    assert robot.gripper_target_pct == 100.0  # still closed: nothing held is dropped


@pytest.mark.parametrize("call,do", [("Base.SendTwistCommand", lambda a: a.command(_hold(a))),
                                     ("BaseCyclic.RefreshFeedback", lambda a: a.state())])
def test_kortex_exception_becomes_arm_error(arm, robot, call, do):
    robot.fail[call] = KServerException("SERVER ERROR: wrong servoing mode")
    with pytest.raises(ArmError) as e:
        do(arm)
    assert isinstance(e.value, SafeStop)
    assert call.split(".")[1] in str(e.value) and "wrong servoing mode" in str(e.value)
    assert isinstance(e.value.__cause__, KServerException)


def test_failed_stop_escalates_to_emergency_stop(arm, robot):
    robot.fail["Base.Stop"] = KServerException("no route")
    with pytest.raises(ArmError, match="Stop"):
        arm.stop()
    assert robot.names()[-1] == "Base.ApplyEmergencyStop" and robot.estopped


def test_fault_bank_and_bad_command_stop_the_run(arm, robot):
    with pytest.raises(ArmError, match="finite ToolCommand"):
        arm.command(ToolCommand(np.array([np.nan, 0, 0]), np.eye(3), 1.0))
    assert not _sent(robot, "Base.SendTwistCommand")
    robot.fault_bank_a = 0x4
    with pytest.raises(ArmError, match="fault_bank_a=0x4"):
        arm.state()


# ---------------------------------------------------------------- pacing

def test_wait_paces_to_the_period(robot):
    with KortexArm(api=fake_kortex_api(robot), period_s=0.02) as arm:
        arm.wait()
        t0 = time.monotonic()
        phases = []
        for _ in range(10):
            arm.wait()
            phases.append(time.monotonic() % 0.02)
        elapsed = time.monotonic() - t0
    assert 0.17 <= elapsed <= 0.5  # ten periods, loosely (a shared machine oversleeps)
    assert sum(p < 0.01 for p in phases) >= 7  # woke just after a multiple of the period
