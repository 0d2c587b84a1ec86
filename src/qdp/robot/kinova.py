"""A Kinova Gen3 (7 DoF, Robotiq 2F-85 gripper) behind the :class:`~qdp.robot.base.Arm` contract,
over Kinova's Kortex Python API.

**Installing the API.** ``kortex_api`` is *not* on the package index (the PyPI package named
``kortex`` is unrelated). Kinova publishes it as a wheel, ``kortex_api-2.6.0.post3-py3-none-any.whl``,
on its artifactory; the link is in the "Download links" section of the README of
https://github.com/Kinovarobotics/kortex. Install it with ``pip install
kortex_api-2.6.0.post3-py3-none-any.whl`` into the venv. It pins an old ``protobuf`` (3.x) that uses
``collections.MutableMapping``, removed in Python 3.10; :func:`load_kortex_api` restores those two
aliases before the import (as Kinova's own examples do).

**Connection** (:class:`KortexArm`): ``TCPTransport`` -> ``RouterClient(transport,
RouterClient.basicErrorCallback)`` -> ``transport.connect(ip, port)`` -> ``SessionManager(router)
.CreateSession(Session_pb2.CreateSessionInfo(username, password, session_inactivity_timeout,
connection_inactivity_timeout))``; then ``BaseClient(router)`` (commands) and
``BaseCyclicClient(router)`` (``RefreshFeedback``), and ``base.SetServoingMode(
ServoingModeInformation(servoing_mode=SINGLE_LEVEL_SERVOING))`` so the base accepts high-level
twist and gripper commands. ``close()`` closes the session (``CloseSession``) and disconnects.

**Streaming, never blocking moves.** :meth:`KortexArm.command` reads the tool pose
(``RefreshFeedback``) and sends one ``SendTwistCommand`` with ``reference_frame =
CARTESIAN_REFERENCE_FRAME_BASE`` and ``duration = 0``: a proportional law toward the target,

    v = gain * (p_target - p),                       clipped to |v| <= max_linear_speed (m/s)
    w = angular_gain * log(R_target R^T),            clipped to |w| <= max_angular_speed (deg/s)

(``log`` the rotation vector, in the base frame, rad; Kortex wants the linear part in m/s and the
angular part in deg/s). The arm keeps that twist until the next command, so the loop must command
every tick (or :meth:`stop`). The gripper gets ``SendGripperCommand`` (``mode = GRIPPER_POSITION``,
one finger, ``finger_identifier = 1``, ``value`` 0 open .. 1 closed) only when the grip command
changes between open (``grip <= 0``: ``value = 0.0``) and closed (``grip > 0``: ``value =
closed_position``, 1.0 by default); the first command always sends one.

**Feedback** (:meth:`KortexArm.state`, ``BaseCyclic_pb2.Feedback``):

* ``base.tool_pose_x/y/z`` m -> ``tool_pos``;
* ``base.tool_pose_theta_x/y/z`` deg -> ``tool_quat``: Kortex's Euler angles are Tait-Bryan
  **extrinsic X-Y-Z** (rotate about the fixed base x by theta_x, then base y by theta_y, then base z
  by theta_z), ``R = Rz(theta_z) Ry(theta_y) Rx(theta_x)`` (scipy's ``from_euler("xyz", ...)``,
  lower case; ROS' ``quaternion_from_euler(..., axes="sxyz")``);
* ``base.tool_twist_linear_*`` m/s and ``tool_twist_angular_*`` deg/s -> ``tool_vel`` (m/s, rad/s);
* ``actuators[i].position`` deg in [0, 360) -> ``joint_pos`` rad wrapped to (-pi, pi];
  ``actuators[i].velocity`` deg/s -> ``joint_vel`` rad/s;
* ``interconnect.gripper_feedback.motor[0].position`` % (0 open, 100 closed) -> ``gripper_width
  = 0.085 m * (1 - position / 100)`` (the 2F-85's stroke; linear in the motor position, an
  approximation of the finger linkage);
* ``base.fault_bank_a`` / ``fault_bank_b`` non-zero -> :class:`~qdp.robot.base.ArmError`.

The state is stamped with ``time.monotonic()`` when the feedback arrives: the host's clock, the
one the RealSense rig stamps its frames with (:mod:`qdp.robot.realsense`).

**Faults.** Any exception raised by a Kortex call (``KServerException``, ``KClientException``, a
lost connection) becomes :class:`~qdp.robot.base.ArmError` naming the call. :meth:`stop` sends
``base.Stop()`` (zero twist, the gripper untouched); if that call fails it sends
``base.ApplyEmergencyStop()`` and raises.

**What was not tried without hardware.** Everything here ran against the faithful fake
:mod:`qdp.robot.kortex_fake` only, not a Gen3. Unverified on an arm: the Euler convention above (from
Kinova's documentation and users' conversions, not measured), the sign and frame of the angular
twist under ``CARTESIAN_REFERENCE_FRAME_BASE``, the 2F-85 width mapping, the gains and caps on the
real dynamics, the feedback latency over TCP, and what the base does when the host dies in the
middle of a twist (the session's ``connection_inactivity_timeout``, 2 s here, is what should stop
it; test this with the e-stop at hand before the first run).
"""

from __future__ import annotations

import collections
import collections.abc
import math
import time
from types import SimpleNamespace

import numpy as np

from qdp.assembly.transforms import mat_to_quat
from qdp.robot.base import ArmError, ArmState, ToolCommand

ROBOTIQ_2F85_STROKE_M = 0.085
"""Opening of the Robotiq 2F-85 at motor position 0 % (fully open), m."""

MAX_LINEAR_SPEED = 0.5
"""The Gen3's Cartesian translation speed limit, m/s: ``max_linear_speed`` may not exceed it."""

INSTALL_HINT = ("Kinova's Kortex Python API (kortex_api) is not installed. It is not on the package index (the "
                "PyPI package 'kortex' is unrelated): download the wheel kortex_api-2.6.0.post3-py3-none-any.whl "
                "from Kinova's artifactory (the 'Download links' of https://github.com/Kinovarobotics/kortex) and "
                "run: pip install kortex_api-2.6.0.post3-py3-none-any.whl")


def load_kortex_api() -> SimpleNamespace:
    """The Kortex classes and message modules :class:`KortexArm` uses, imported now.

    Returns a namespace with ``TCPTransport``, ``RouterClient``, ``RouterClientSendOptions``,
    ``SessionManager``, ``BaseClient``, ``BaseCyclicClient``, ``Base_pb2``, ``Session_pb2``.
    Raises ``ImportError`` with the install instructions when ``kortex_api`` is absent.
    """
    # kortex_api 2.6 pins protobuf 3.x, which still reaches for these aliases (gone in Python 3.10).
    for name in ("MutableMapping", "MutableSequence"):
        if not hasattr(collections, name):
            setattr(collections, name, getattr(collections.abc, name))
    try:
        from kortex_api.autogen.client_stubs.BaseClientRpc import BaseClient
        from kortex_api.autogen.client_stubs.BaseCyclicClientRpc import BaseCyclicClient
        from kortex_api.autogen.messages import Base_pb2, Session_pb2
        from kortex_api.RouterClient import RouterClient, RouterClientSendOptions
        from kortex_api.SessionManager import SessionManager
        from kortex_api.TCPTransport import TCPTransport
    except ImportError as e:
        raise ImportError(f"{INSTALL_HINT} (import failed: {e})") from e
    return SimpleNamespace(TCPTransport=TCPTransport, RouterClient=RouterClient,
                           RouterClientSendOptions=RouterClientSendOptions, SessionManager=SessionManager,
                           BaseClient=BaseClient, BaseCyclicClient=BaseCyclicClient, Base_pb2=Base_pb2,
                           Session_pb2=Session_pb2)


# ---------------------------------------------------------------- conversions (pure functions)

def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def kortex_euler_to_mat(theta_deg) -> np.ndarray:
    """``(3, 3)`` rotation of Kortex's ``(theta_x, theta_y, theta_z)`` degrees: extrinsic X-Y-Z,
    ``R = Rz(theta_z) Ry(theta_y) Rx(theta_x)`` (module docstring)."""
    tx, ty, tz = np.radians(np.asarray(theta_deg, dtype=np.float64).reshape(3))
    return _rz(tz) @ _ry(ty) @ _rx(tx)


def mat_to_kortex_euler(R) -> np.ndarray:
    """``(3,)`` Kortex ``(theta_x, theta_y, theta_z)`` degrees of a rotation matrix (the inverse of
    :func:`kortex_euler_to_mat`; theta_y in [-90, 90], at the singularity theta_x = 0)."""
    R = np.asarray(R, dtype=np.float64)
    ty = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    if math.cos(ty) > 1e-9:
        tx, tz = math.atan2(R[2, 1], R[2, 2]), math.atan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: only theta_z -/+ theta_x is defined
        tx, tz = 0.0, math.atan2(-R[0, 1], R[1, 1])
    return np.degrees([tx, ty, tz])


def rotation_vector(R) -> np.ndarray:
    """``(3,)`` axis * angle (rad, angle in [0, pi]) of a rotation matrix."""
    q = mat_to_quat(np.asarray(R, dtype=np.float64))  # w >= 0
    v = q[1:]
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        return np.zeros(3)
    return v / n * (2.0 * math.atan2(n, q[0]))


def wrap_deg_to_rad(deg) -> np.ndarray:
    """Degrees (Kortex's joint positions, [0, 360)) to radians wrapped to (-pi, pi]."""
    r = np.radians(np.asarray(deg, dtype=np.float64))
    w = np.mod(r + np.pi, 2 * np.pi) - np.pi  # [-pi, pi)
    return np.where(w <= -np.pi, w + 2 * np.pi, w)


def gripper_width_from_position(position_pct: float, stroke_m: float = ROBOTIQ_2F85_STROKE_M) -> float:
    """Opening, m, of a Robotiq 2F-85 at motor position ``position_pct`` (0 open .. 100 closed)."""
    return float(stroke_m * (1.0 - float(position_pct) / 100.0))


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v


def twist_toward(pos, R, target_pos, target_R, gain: float, angular_gain: float,
                 max_linear: float, max_angular_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The proportional tool twist from the pose ``(pos (3,) m, R (3, 3))`` toward the target,
    both in the base frame: ``(linear (3,) m/s, angular (3,) deg/s)``, each clipped in norm to its
    cap (the direction kept)."""
    lin = gain * (np.asarray(target_pos, dtype=np.float64) - np.asarray(pos, dtype=np.float64))
    ang = angular_gain * rotation_vector(np.asarray(target_R, dtype=np.float64) @ np.asarray(R, dtype=np.float64).T)
    return _clip_norm(lin, max_linear), _clip_norm(np.degrees(ang), max_angular_deg)


# ---------------------------------------------------------------- the arm

class KortexArm:
    """A Kinova Gen3 7-DoF arm with a Robotiq 2F-85 (an :class:`~qdp.robot.base.Arm`; module
    docstring for the calls, the units and what was not tried on hardware).

    Args:
        ip, port: the arm's address (factory default 192.168.1.10, TCP port 10000).
        username, password: the Kortex session's credentials (factory default admin/admin).
        period_s: control period, s (``wait()`` paces to it; 0.1 s: 10 Hz).
        gain: proportional gain of the translation, 1/s (the twist is ``gain * error``).
        angular_gain: of the rotation, 1/s (default: ``gain``).
        max_linear_speed: cap on the commanded translation speed, m/s (0.1; at most 0.5).
        max_angular_speed: cap on the commanded rotation speed, deg/s (30).
        closed_position: the gripper's closed command, 0..1 (1.0 fully closed; less to limit
            the squeeze on a part).
        gripper_stroke_m: the gripper's opening at 0 %, m (0.085 for the 2F-85).
        session_inactivity_timeout_ms, connection_inactivity_timeout_ms: the Kortex session's.
        api: the Kortex classes (:func:`load_kortex_api`'s namespace); default: import
            ``kortex_api`` now. Tests pass :func:`qdp.robot.kortex_fake.fake_kortex_api`.

    Connects, opens a session and sets single-level servoing when constructed; :meth:`close`
    (or leaving a ``with`` block) stops the arm and closes the session.
    """

    realtime = True
    n_joints = 7

    def __init__(self, ip: str = "192.168.1.10", port: int = 10000, username: str = "admin",
                 password: str = "admin", period_s: float = 0.1, *, gain: float = 5.0,
                 angular_gain: float | None = None, max_linear_speed: float = 0.1,
                 max_angular_speed: float = 30.0, closed_position: float = 1.0,
                 gripper_stroke_m: float = ROBOTIQ_2F85_STROKE_M, session_inactivity_timeout_ms: int = 60000,
                 connection_inactivity_timeout_ms: int = 2000, api=None):
        for name, v in (("period_s", period_s), ("gain", gain), ("max_linear_speed", max_linear_speed),
                        ("max_angular_speed", max_angular_speed), ("gripper_stroke_m", gripper_stroke_m)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"KortexArm: {name} must be a positive number, got {v}")
        if max_linear_speed > MAX_LINEAR_SPEED:
            raise ValueError(f"KortexArm: max_linear_speed {max_linear_speed} m/s exceeds the Gen3's "
                             f"{MAX_LINEAR_SPEED} m/s; deployments start at 0.1 m/s")
        if not 0.0 < closed_position <= 1.0:
            raise ValueError(f"KortexArm: closed_position is the gripper's command when closed, in (0, 1], "
                             f"got {closed_position}")
        self.ip, self.port = str(ip), int(port)
        self.period_s = float(period_s)
        self.gain = float(gain)
        self.angular_gain = float(gain if angular_gain is None else angular_gain)
        self.max_linear_speed = float(max_linear_speed)
        self.max_angular_speed = float(max_angular_speed)
        self.closed_position = float(closed_position)
        self.gripper_stroke_m = float(gripper_stroke_m)
        self.api = load_kortex_api() if api is None else api
        self._grip_closed: bool | None = None  # the last gripper command sent (None: none yet)
        self._session = None
        self._transport = None
        self.closed = False
        self.last_twist: tuple[np.ndarray, np.ndarray] | None = None
        """The last twist sent: ``(linear (3,) m/s, angular (3,) deg/s)``, base frame."""

        a = self.api
        self._transport = self._call("TCPTransport()", a.TCPTransport)
        self._router = self._call("RouterClient()", a.RouterClient, self._transport, a.RouterClient.basicErrorCallback)
        self._call(f"connect to {self.ip}:{self.port}", self._transport.connect, self.ip, self.port)
        info = a.Session_pb2.CreateSessionInfo()
        info.username = str(username)
        info.password = str(password)
        info.session_inactivity_timeout = int(session_inactivity_timeout_ms)
        info.connection_inactivity_timeout = int(connection_inactivity_timeout_ms)
        self._session = self._call("SessionManager()", a.SessionManager, self._router)
        self._call(f"CreateSession as {username!r}", self._session.CreateSession, info)
        self.base = self._call("BaseClient()", a.BaseClient, self._router)
        self.base_cyclic = self._call("BaseCyclicClient()", a.BaseCyclicClient, self._router)
        mode = a.Base_pb2.ServoingModeInformation()
        mode.servoing_mode = a.Base_pb2.SINGLE_LEVEL_SERVOING
        self._call("SetServoingMode(SINGLE_LEVEL_SERVOING)", self.base.SetServoingMode, mode)

    # ------------------------------------------------------------ plumbing
    def _call(self, what: str, fn, *args):
        """``fn(*args)``, any exception of it an :class:`ArmError` naming the call."""
        try:
            return fn(*args)
        except ArmError:
            raise
        except Exception as e:
            raise ArmError(f"Kinova Gen3 at {self.ip}:{self.port}: {what} failed ({type(e).__name__}: {e}); "
                           "check the arm's power, network cable and fault LED (Kinova Web App), clear any "
                           "fault, then restart the run") from e

    def _feedback(self):
        if self.closed:
            raise ArmError("KortexArm is closed; make a new one to drive the arm")
        fb = self._call("BaseCyclic.RefreshFeedback()", self.base_cyclic.RefreshFeedback)
        fa, fbk = int(fb.base.fault_bank_a), int(fb.base.fault_bank_b)
        if fa or fbk:
            raise ArmError(f"Kinova Gen3 at {self.ip}: the base reports a fault (fault_bank_a={fa:#x}, "
                           f"fault_bank_b={fbk:#x}; see Base.SafetyIdentifier); look at the arm, clear the fault "
                           "in the Kinova Web App, then restart the run")
        return fb

    @staticmethod
    def _tool_pose(fb) -> tuple[np.ndarray, np.ndarray]:
        b = fb.base
        pos = np.array([b.tool_pose_x, b.tool_pose_y, b.tool_pose_z], dtype=np.float64)
        R = kortex_euler_to_mat([b.tool_pose_theta_x, b.tool_pose_theta_y, b.tool_pose_theta_z])
        return pos, R

    # ------------------------------------------------------------ the contract
    def state(self) -> ArmState:
        """Refresh the cyclic feedback and convert it (module docstring), stamped with
        ``time.monotonic()`` on arrival."""
        fb = self._feedback()
        t = time.monotonic()
        acts = list(fb.actuators)
        if len(acts) != self.n_joints:
            raise ArmError(f"Kinova Gen3 at {self.ip}: feedback has {len(acts)} actuators, expected "
                           f"{self.n_joints} (is this a 6-DoF arm?)")
        motors = list(fb.interconnect.gripper_feedback.motor)
        if not motors:
            raise ArmError(f"Kinova Gen3 at {self.ip}: no gripper in the feedback; connect the Robotiq 2F-85 "
                           "and check it in the Kinova Web App")
        b = fb.base
        pos, R = self._tool_pose(fb)
        vel = np.concatenate([[b.tool_twist_linear_x, b.tool_twist_linear_y, b.tool_twist_linear_z],
                              np.radians([b.tool_twist_angular_x, b.tool_twist_angular_y, b.tool_twist_angular_z])])
        return ArmState(time=t,
                        joint_pos=wrap_deg_to_rad([a.position for a in acts]),
                        joint_vel=np.radians(np.array([a.velocity for a in acts], dtype=np.float64)),
                        tool_pos=pos, tool_quat=mat_to_quat(R), tool_vel=vel.astype(np.float64),
                        gripper_width=gripper_width_from_position(motors[0].position, self.gripper_stroke_m)).check()

    def command(self, cmd: ToolCommand) -> None:
        """Stream one twist toward ``cmd`` (and the gripper, when its command changes); returns at once."""
        if not isinstance(cmd, ToolCommand) or not cmd.finite():
            raise ArmError(f"KortexArm.command needs a finite ToolCommand, got {cmd!r}; stopping")
        fb = self._feedback()
        pos, R = self._tool_pose(fb)
        lin, ang = twist_toward(pos, R, cmd.pos, cmd.rot, self.gain, self.angular_gain,
                                self.max_linear_speed, self.max_angular_speed)
        B = self.api.Base_pb2
        tc = B.TwistCommand()
        tc.reference_frame = B.CARTESIAN_REFERENCE_FRAME_BASE
        tc.duration = 0  # until the next command
        tw = tc.twist
        tw.linear_x, tw.linear_y, tw.linear_z = (float(x) for x in lin)
        tw.angular_x, tw.angular_y, tw.angular_z = (float(x) for x in ang)
        self._call("Base.SendTwistCommand()", self.base.SendTwistCommand, tc)
        self.last_twist = (lin, ang)
        closed = float(cmd.grip) > 0
        if closed != self._grip_closed:
            gc = B.GripperCommand()
            gc.mode = B.GRIPPER_POSITION
            finger = gc.gripper.finger.add()
            finger.finger_identifier = 1
            finger.value = self.closed_position if closed else 0.0
            self._call(f"Base.SendGripperCommand({'close' if closed else 'open'})", self.base.SendGripperCommand, gc)
            self._grip_closed = closed

    def wait(self) -> None:
        """Sleep until the next multiple of ``period_s`` on ``time.monotonic()``."""
        now = time.monotonic()
        nxt = (math.floor(now / self.period_s) + 1) * self.period_s
        time.sleep(max(0.0, nxt - now))

    def stop(self) -> None:
        """Hold where the arm is: ``Base.Stop()`` (zero twist); the gripper is left as it is. If
        ``Stop`` fails, ``ApplyEmergencyStop`` is sent and :class:`ArmError` raised."""
        if self.closed:
            return
        try:
            self._call("Base.Stop()", self.base.Stop)
        except ArmError:
            try:
                self.base.ApplyEmergencyStop()
            except Exception:
                pass
            raise
        self.last_twist = (np.zeros(3), np.zeros(3))

    def emergency_stop(self) -> None:
        """``Base.ApplyEmergencyStop()``: the arm brakes and leaves servoing (clear it on the arm)."""
        self._call("Base.ApplyEmergencyStop()", self.base.ApplyEmergencyStop)

    # ------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Stop the arm, close the session and disconnect (idempotent; errors while closing are
        swallowed after the stop has been tried)."""
        if self.closed:
            return
        try:
            self.stop()
        except ArmError:
            pass
        self.closed = True
        try:
            if self._session is not None:
                opts = self.api.RouterClientSendOptions()
                opts.timeout_ms = 1000
                self._session.CloseSession(opts)
        except Exception:
            pass
        try:
            if self._transport is not None:
                self._transport.disconnect()
        except Exception:
            pass

    def __enter__(self) -> "KortexArm":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["INSTALL_HINT", "KortexArm", "gripper_width_from_position", "kortex_euler_to_mat", "load_kortex_api",
           "mat_to_kortex_euler", "rotation_vector", "twist_toward", "wrap_deg_to_rad"]
