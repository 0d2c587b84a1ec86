"""A faithful fake of the part of Kinova's Kortex Python API that :class:`~qdp.robot.kinova.KortexArm`
uses: for the tests, and for a dry run of ``qdp deploy --arm kinova_gen3`` on a machine without an arm.

It mimics the real package's *structure* — the modules ``kortex_api.TCPTransport``,
``kortex_api.RouterClient``, ``kortex_api.SessionManager``,
``kortex_api.autogen.client_stubs.BaseClientRpc`` (``BaseClient``),
``kortex_api.autogen.client_stubs.BaseCyclicClientRpc`` (``BaseCyclicClient``),
``kortex_api.autogen.messages.{Base_pb2, BaseCyclic_pb2, Session_pb2, InterconnectCyclic_pb2,
GripperCyclic_pb2}`` and ``kortex_api.Exceptions.KServerException`` — and its *messages*: objects
with the real field names that, like protobuf messages, refuse unknown fields and assignment to a
sub-message, with ``repeated`` fields that grow with ``add()``. Enum values are the real ones
(``CARTESIAN_REFERENCE_FRAME_BASE = 3``, ``GRIPPER_POSITION = 3``, ``SINGLE_LEVEL_SERVOING = 2``).

Behind the clients sits a :class:`FakeGen3`: a tool pose that integrates the commanded twist over
(monotonic) time — linear m/s and angular deg/s in the base frame, the rotation by the exponential
map — a gripper that moves toward its commanded position at ``gripper_speed`` %/s, seven joints that
stay where they are set (no kinematics), fault banks, and a log of every call (:attr:`FakeGen3.calls`).
Calls before ``connect`` / ``CreateSession`` raise, as the real router does; ``fail`` makes the
next call of a name raise ``KServerException``.

Use :func:`fake_kortex_api` for the namespace :class:`~qdp.robot.kinova.KortexArm` takes as ``api=``,
or :func:`fake_kortex_modules` to put the fake under the real module names in ``sys.modules`` (then
:func:`qdp.robot.kinova.load_kortex_api` imports it through the real import path).
"""

from __future__ import annotations

import copy
import time
import types

import numpy as np

from qdp.assembly.transforms import axis_angle_to_quat, quat_to_mat
from qdp.robot.kinova import kortex_euler_to_mat, mat_to_kortex_euler

# ---------------------------------------------------------------- protobuf-like messages


class _Repeated(list):
    """A repeated message field: ``add(**fields)`` appends a new element and returns it."""

    def __init__(self, cls):
        super().__init__()
        self._cls = cls

    def add(self, **kw):
        m = self._cls(**kw)
        self.append(m)
        return m


class _Message:
    """Fields: scalars (a default value), sub-messages (a ``_Message`` class) and repeated
    sub-messages (a one-element tuple of a class)."""

    FIELDS: dict = {}

    def __init__(self, **kw):
        for name, spec in self.FIELDS.items():
            if isinstance(spec, tuple):
                v = _Repeated(spec[0])
            elif isinstance(spec, type) and issubclass(spec, _Message):
                v = spec()
            else:
                v = spec
            object.__setattr__(self, name, v)
        for k, v in kw.items():
            setattr(self, k, v)

    def __setattr__(self, name, value):
        spec = self.FIELDS.get(name, _Message)
        if name not in self.FIELDS:
            raise AttributeError(f'Assignment not allowed (no field "{name}" in protocol message object '
                                 f"{type(self).__name__}).")
        if isinstance(spec, tuple) or (isinstance(spec, type) and issubclass(spec, _Message)):
            raise AttributeError(f'Assignment not allowed to field "{name}" in protocol message object '
                                 f"{type(self).__name__} (a sub-message: set its fields).")
        if isinstance(spec, (int, float)) and not isinstance(value, (int, float, np.integer, np.floating)):
            raise TypeError(f"{value!r} has type {type(value).__name__}, but expected one of: int, float "
                            f"(field {type(self).__name__}.{name})")
        if isinstance(spec, int) and isinstance(value, (float, np.floating)):
            raise TypeError(f"{value!r} has type {type(value).__name__}, but expected one of: int "
                            f"(field {type(self).__name__}.{name})")
        if isinstance(spec, str) and not isinstance(value, str):
            raise TypeError(f"{value!r} has type {type(value).__name__}, but expected str "
                            f"(field {type(self).__name__}.{name})")
        object.__setattr__(self, name, type(spec)(value) if isinstance(spec, (int, float)) else value)

    def __repr__(self):
        return f"{type(self).__name__}({', '.join(f'{k}={getattr(self, k)!r}' for k in self.FIELDS)})"


def _msg(name: str, fields: dict) -> type:
    return type(name, (_Message,), {"FIELDS": fields})


# Session_pb2
CreateSessionInfo = _msg("CreateSessionInfo", {"username": "", "password": "", "session_inactivity_timeout": 0,
                                               "connection_inactivity_timeout": 0})
# Base_pb2
ServoingModeInformation = _msg("ServoingModeInformation", {"servoing_mode": 0})
Twist = _msg("Twist", {k: 0.0 for k in ("linear_x", "linear_y", "linear_z", "angular_x", "angular_y", "angular_z")})
TwistCommand = _msg("TwistCommand", {"reference_frame": 0, "twist": Twist, "duration": 0})
Finger = _msg("Finger", {"finger_identifier": 0, "value": 0.0})
Gripper = _msg("Gripper", {"finger": (Finger,)})
GripperCommand = _msg("GripperCommand", {"mode": 0, "gripper": Gripper, "duration": 0})
# BaseCyclic_pb2 / InterconnectCyclic_pb2 / GripperCyclic_pb2
_BASE_FEEDBACK = ["active_state_connection_identifier", "active_state", "arm_voltage", "arm_current",
                  "temperature_cpu", "temperature_ambient", "tool_pose_x", "tool_pose_y", "tool_pose_z",
                  "tool_pose_theta_x", "tool_pose_theta_y", "tool_pose_theta_z", "tool_twist_linear_x",
                  "tool_twist_linear_y", "tool_twist_linear_z", "tool_twist_angular_x", "tool_twist_angular_y",
                  "tool_twist_angular_z", "tool_external_wrench_force_x", "tool_external_wrench_force_y",
                  "tool_external_wrench_force_z", "fault_bank_a", "fault_bank_b", "warning_bank_a", "warning_bank_b"]
BaseFeedback = _msg("BaseFeedback", {k: (0 if k.endswith(("bank_a", "bank_b", "identifier", "active_state")) else 0.0)
                                     for k in _BASE_FEEDBACK})
ActuatorFeedback = _msg("ActuatorFeedback", {"command_id": 0, "status_flags": 0, "position": 0.0, "velocity": 0.0,
                                             "torque": 0.0, "current_motor": 0.0, "fault_bank_a": 0, "fault_bank_b": 0})
MotorFeedback = _msg("MotorFeedback", {"motor_id": 0, "position": 0.0, "velocity": 0.0, "force": 0.0,
                                       "current_motor": 0.0})
GripperFeedback = _msg("GripperFeedback", {"status_flags": 0, "fault_bank_a": 0, "fault_bank_b": 0,
                                           "motor": (MotorFeedback,)})
InterconnectFeedback = _msg("InterconnectFeedback", {"status_flags": 0, "fault_bank_a": 0, "fault_bank_b": 0,
                                                     "gripper_feedback": GripperFeedback})
Feedback = _msg("Feedback", {"frame_id": 0, "base": BaseFeedback, "actuators": (ActuatorFeedback,),
                             "interconnect": InterconnectFeedback})

ENUMS = {
    "UNSPECIFIED_CARTESIAN_REFERENCE_FRAME": 0, "CARTESIAN_REFERENCE_FRAME_MIXED": 1,
    "CARTESIAN_REFERENCE_FRAME_TOOL": 2, "CARTESIAN_REFERENCE_FRAME_BASE": 3,
    "UNSPECIFIED_GRIPPER_MODE": 0, "GRIPPER_FORCE": 1, "GRIPPER_SPEED": 2, "GRIPPER_POSITION": 3,
    "UNSPECIFIED_SERVOING_MODE": 0, "MULTI_LEVEL_SERVOING": 1, "SINGLE_LEVEL_SERVOING": 2,
    "LOW_LEVEL_SERVOING": 3, "BYPASS_SERVOING": 4,
}


class KServerException(Exception):
    """The real API's error of a call the arm refused (``kortex_api.Exceptions.KServerException``)."""


class KClientException(Exception):
    """The real API's error of a call that never reached the arm (no connection, no session)."""


# ---------------------------------------------------------------- the simulated arm


class FakeGen3:
    """What the fake clients talk to (module docstring).

    Attributes:
        tool_pos: ``(3,)`` m; ``tool_rot``: ``(3, 3)``; both base frame.
        joints_deg: ``(7,)`` actuator positions, deg in [0, 360).
        gripper_pct: 0 open .. 100 closed; ``gripper_target_pct`` where it is going.
        twist: ``(6,)`` the active twist, linear m/s and angular deg/s, base frame.
        fault_bank_a / fault_bank_b: reported in the feedback.
        calls: ``(name, deep copy of the argument or None)`` of every call, in order.
        fail: ``{call name: exception}``; the next call of that name raises it (once).
        clock: seconds, ``time.monotonic`` unless given.
    """

    def __init__(self, tool_pos=(0.45, 0.0, 0.30), tool_euler_deg=(180.0, 0.0, 90.0), joints_deg=None,
                 gripper_pct: float = 0.0, gripper_speed: float = 200.0, clock=time.monotonic):
        self.tool_pos = np.array(tool_pos, dtype=np.float64)
        self.tool_rot = kortex_euler_to_mat(tool_euler_deg)
        self.joints_deg = np.array(joints_deg if joints_deg is not None else [0, 15, 180, 230, 0, 55, 90], dtype=np.float64)
        self.joint_vel_deg = np.zeros(7)
        self.gripper_pct = float(gripper_pct)
        self.gripper_target_pct = float(gripper_pct)
        self.gripper_speed = float(gripper_speed)
        self.twist = np.zeros(6)
        self.fault_bank_a = 0
        self.fault_bank_b = 0
        self.servoing_mode = ENUMS["SINGLE_LEVEL_SERVOING"]
        self.connected = False
        self.session = False
        self.estopped = False
        self.calls: list[tuple[str, object]] = []
        self.fail: dict[str, Exception] = {}
        self.clock = clock
        self._t = clock()

    # -- the log and the checks every real call goes through
    def _enter(self, name: str, arg=None, needs_session: bool = True):
        self.calls.append((name, copy.deepcopy(arg)))
        if name in self.fail:
            raise self.fail.pop(name)
        if needs_session and not (self.connected and self.session):
            raise KClientException(f"{name}: no session (connect the transport and CreateSession first)")

    def names(self) -> list[str]:
        """The names of the calls so far."""
        return [n for n, _ in self.calls]

    def integrate(self) -> None:
        """Advance the pose by the active twist and the gripper toward its target, to now."""
        t = self.clock()
        dt, self._t = max(0.0, t - self._t), t
        if dt == 0.0:
            return
        self.tool_pos = self.tool_pos + self.twist[:3] * dt
        w = np.radians(self.twist[3:])
        n = float(np.linalg.norm(w))
        if n > 0:
            self.tool_rot = quat_to_mat(axis_angle_to_quat(w / n, n * dt)) @ self.tool_rot
        step = self.gripper_speed * dt
        d = self.gripper_target_pct - self.gripper_pct
        self.gripper_pct += max(-step, min(step, d))

    def feedback(self) -> Feedback:
        self.integrate()
        fb = Feedback()
        b = fb.base
        b.tool_pose_x, b.tool_pose_y, b.tool_pose_z = (float(v) for v in self.tool_pos)
        b.tool_pose_theta_x, b.tool_pose_theta_y, b.tool_pose_theta_z = (float(v) for v in mat_to_kortex_euler(self.tool_rot))
        (b.tool_twist_linear_x, b.tool_twist_linear_y, b.tool_twist_linear_z,
         b.tool_twist_angular_x, b.tool_twist_angular_y, b.tool_twist_angular_z) = (float(v) for v in self.twist)
        b.fault_bank_a, b.fault_bank_b = int(self.fault_bank_a), int(self.fault_bank_b)
        for p, v in zip(np.mod(self.joints_deg, 360.0), self.joint_vel_deg):
            fb.actuators.add(position=float(p), velocity=float(v))
        fb.interconnect.gripper_feedback.motor.add(position=float(self.gripper_pct))
        return fb


def fake_kortex_api(robot: FakeGen3 | None = None) -> types.SimpleNamespace:
    """The namespace :func:`qdp.robot.kinova.load_kortex_api` returns, over ``robot`` (a new
    :class:`FakeGen3` if None; reachable as the namespace's ``robot``)."""
    mods = fake_kortex_modules(robot)
    robot = mods["kortex_api"].robot
    m = "kortex_api.autogen.messages."
    return types.SimpleNamespace(
        TCPTransport=mods["kortex_api.TCPTransport"].TCPTransport,
        RouterClient=mods["kortex_api.RouterClient"].RouterClient,
        RouterClientSendOptions=mods["kortex_api.RouterClient"].RouterClientSendOptions,
        SessionManager=mods["kortex_api.SessionManager"].SessionManager,
        BaseClient=mods["kortex_api.autogen.client_stubs.BaseClientRpc"].BaseClient,
        BaseCyclicClient=mods["kortex_api.autogen.client_stubs.BaseCyclicClientRpc"].BaseCyclicClient,
        Base_pb2=mods[m + "Base_pb2"], Session_pb2=mods[m + "Session_pb2"], robot=robot)


def fake_kortex_modules(robot: FakeGen3 | None = None) -> dict[str, types.ModuleType]:
    """``{module name: module}`` of the fake under the real names (put them in ``sys.modules``);
    the package module ``kortex_api`` carries the :class:`FakeGen3` as ``robot``."""
    robot = robot if robot is not None else FakeGen3()

    class TCPTransport:
        def connect(self, ip: str, port: int):
            robot._enter("TCPTransport.connect", (ip, port), needs_session=False)
            robot.connected = True

        def disconnect(self):
            robot._enter("TCPTransport.disconnect", needs_session=False)
            robot.connected = robot.session = False

    class RouterClientSendOptions:
        def __init__(self):
            self.andForget = False
            self.delay_ms = 0
            self.timeout_ms = 10000

    class RouterClient:
        def __init__(self, transport, errorCallback=None):
            if not isinstance(transport, TCPTransport):
                raise TypeError("RouterClient needs a transport (TCPTransport or UDPTransport)")
            self.transport = transport
            self.errorCallback = errorCallback

        @staticmethod
        def basicErrorCallback(exception):
            print(f"Kortex router error: {exception}")

    class SessionManager:
        def __init__(self, router):
            if not isinstance(router, RouterClient):
                raise TypeError("SessionManager needs a RouterClient")

        def CreateSession(self, info):
            robot._enter("SessionManager.CreateSession", info, needs_session=False)
            if not isinstance(info, CreateSessionInfo):
                raise TypeError("CreateSession takes a Session_pb2.CreateSessionInfo")
            if not robot.connected:
                raise KClientException("CreateSession: the transport is not connected")
            if not info.username:
                raise KServerException("CreateSession: empty username")
            robot.session = True

        def CloseSession(self, options=None):
            robot._enter("SessionManager.CloseSession", None, needs_session=False)
            robot.session = False

    class BaseClient:
        def __init__(self, router):
            if not isinstance(router, RouterClient):
                raise TypeError("BaseClient needs a RouterClient")

        def SetServoingMode(self, info):
            robot._enter("Base.SetServoingMode", info)
            if not isinstance(info, ServoingModeInformation):
                raise TypeError("SetServoingMode takes a Base_pb2.ServoingModeInformation")
            robot.servoing_mode = info.servoing_mode

        def SendTwistCommand(self, cmd):
            robot._enter("Base.SendTwistCommand", cmd)
            if not isinstance(cmd, TwistCommand):
                raise TypeError("SendTwistCommand takes a Base_pb2.TwistCommand")
            if robot.servoing_mode != ENUMS["SINGLE_LEVEL_SERVOING"] or robot.estopped:
                raise KServerException("SendTwistCommand: the base is not in single-level servoing")
            if cmd.reference_frame != ENUMS["CARTESIAN_REFERENCE_FRAME_BASE"]:
                raise NotImplementedError("the fake integrates twists in CARTESIAN_REFERENCE_FRAME_BASE only")
            robot.integrate()
            t = cmd.twist
            robot.twist = np.array([t.linear_x, t.linear_y, t.linear_z, t.angular_x, t.angular_y, t.angular_z])

        def SendGripperCommand(self, cmd):
            robot._enter("Base.SendGripperCommand", cmd)
            if not isinstance(cmd, GripperCommand):
                raise TypeError("SendGripperCommand takes a Base_pb2.GripperCommand")
            if cmd.mode != ENUMS["GRIPPER_POSITION"]:
                raise NotImplementedError("the fake models GRIPPER_POSITION commands only")
            if len(cmd.gripper.finger) != 1:
                raise KServerException("SendGripperCommand: the 2F-85 takes one finger")
            robot.integrate()
            robot.gripper_target_pct = 100.0 * min(1.0, max(0.0, cmd.gripper.finger[0].value))

        def Stop(self):
            robot._enter("Base.Stop")
            robot.integrate()
            robot.twist = np.zeros(6)

        def ApplyEmergencyStop(self):
            robot._enter("Base.ApplyEmergencyStop")
            robot.integrate()
            robot.twist = np.zeros(6)
            robot.estopped = True

    class BaseCyclicClient:
        def __init__(self, router):
            if not isinstance(router, RouterClient):
                raise TypeError("BaseCyclicClient needs a RouterClient")

        def RefreshFeedback(self):
            robot._enter("BaseCyclic.RefreshFeedback")
            return robot.feedback()

    def module(name: str, **attrs) -> types.ModuleType:
        m = types.ModuleType(name, "qdp's fake of Kinova's Kortex API (qdp.robot.kortex_fake)")
        for k, v in attrs.items():
            setattr(m, k, v)
        return m

    msgs = "kortex_api.autogen.messages"
    stubs = "kortex_api.autogen.client_stubs"
    mods = {
        "kortex_api": module("kortex_api", robot=robot),
        "kortex_api.TCPTransport": module("kortex_api.TCPTransport", TCPTransport=TCPTransport),
        "kortex_api.RouterClient": module("kortex_api.RouterClient", RouterClient=RouterClient,
                                          RouterClientSendOptions=RouterClientSendOptions),
        "kortex_api.SessionManager": module("kortex_api.SessionManager", SessionManager=SessionManager),
        "kortex_api.Exceptions": module("kortex_api.Exceptions"),
        "kortex_api.Exceptions.KServerException": module("kortex_api.Exceptions.KServerException",
                                                         KServerException=KServerException),
        "kortex_api.Exceptions.KClientException": module("kortex_api.Exceptions.KClientException",
                                                         KClientException=KClientException),
        "kortex_api.autogen": module("kortex_api.autogen"),
        stubs: module(stubs),
        f"{stubs}.BaseClientRpc": module(f"{stubs}.BaseClientRpc", BaseClient=BaseClient),
        f"{stubs}.BaseCyclicClientRpc": module(f"{stubs}.BaseCyclicClientRpc", BaseCyclicClient=BaseCyclicClient),
        msgs: module(msgs),
        f"{msgs}.Session_pb2": module(f"{msgs}.Session_pb2", CreateSessionInfo=CreateSessionInfo),
        f"{msgs}.Base_pb2": module(f"{msgs}.Base_pb2", ServoingModeInformation=ServoingModeInformation, Twist=Twist,
                                   TwistCommand=TwistCommand, Finger=Finger, Gripper=Gripper,
                                   GripperCommand=GripperCommand, **ENUMS),
        f"{msgs}.BaseCyclic_pb2": module(f"{msgs}.BaseCyclic_pb2", Feedback=Feedback, BaseFeedback=BaseFeedback,
                                         ActuatorFeedback=ActuatorFeedback),
        f"{msgs}.InterconnectCyclic_pb2": module(f"{msgs}.InterconnectCyclic_pb2", Feedback=InterconnectFeedback),
        f"{msgs}.GripperCyclic_pb2": module(f"{msgs}.GripperCyclic_pb2", Feedback=GripperFeedback,
                                            MotorFeedback=MotorFeedback),
    }
    # packages hold their sub-modules as attributes, as after a real import
    for name, mod in mods.items():
        if "." in name:
            parent, child = name.rsplit(".", 1)
            if parent in mods and not hasattr(mods[parent], child):
                setattr(mods[parent], child, mod)
    for name in mods:
        if any(other.startswith(name + ".") for other in mods):
            mods[name].__path__ = []  # a package
    return mods


__all__ = ["FakeGen3", "KClientException", "KServerException", "fake_kortex_api", "fake_kortex_modules"]
