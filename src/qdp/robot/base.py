"""The two contracts a deployment runs on: an *arm* and a *rig*.

Everything the deployment loop (:mod:`qdp.agent.deploy`) knows of the world comes through
these two objects; the simulator implements both (:mod:`qdp.robot.sim`), and so do the
hardware back-ends (:mod:`qdp.robot.kinova`, :mod:`qdp.robot.realsense`).

Frames and units: every pose is in the **robot base frame** (in simulation the world frame, in
which the arm's base sits), positions in m, quaternions ``(w, x, y, z)``, times in s on the
clock of the arm (``ArmState.time``) and of the rig (``FrameSet.stamps``) — one clock for both
(a real rig stamps frames with the host's monotonic clock, the arm's state is stamped on
arrival with the same clock).

* :class:`Arm` — ``state()`` (joints, tool pose, gripper opening, time stamp), ``command(cmd)``
  (stream a tool-pose target and a gripper command; returns at once, never a blocking move),
  ``wait()`` (until the next control tick), ``stop()`` (hold where it is: zero velocity, the
  gripper left as it is so nothing held is dropped).
* :class:`Rig` — a :class:`~qdp.perception.frames.FrameSource` (``cameras``, ``read()`` returning
  each camera's latest time-stamped calibrated frame) that also gives the planner its colour
  image (``planner_frame(name)``) and the loop its clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from qdp.assembly.transforms import mat_from_rot6d, mat_to_quat, quat_to_mat, rot6d_from_mat
from qdp.common.errors import SafeStop
from qdp.perception.frames import FrameSet


class ArmError(SafeStop):
    """The arm cannot go on (a fault, a lost connection, a state that is not finite); the loop
    stops it and ends the run."""


@dataclass(frozen=True)
class ArmState:
    """What the arm's own sensors report.

    Attributes:
        time: when the state was read, s (the loop's clock).
        joint_pos: ``(7,)`` rad; ``joint_vel``: ``(7,)`` rad/s.
        tool_pos: ``(3,)`` m, the tool-centre point in the robot base frame.
        tool_quat: ``(4,)`` wxyz.
        tool_vel: ``(6,)`` linear m/s then angular rad/s, base frame.
        gripper_width: opening between the finger pads, m.
    """

    time: float
    joint_pos: np.ndarray
    joint_vel: np.ndarray
    tool_pos: np.ndarray
    tool_quat: np.ndarray
    tool_vel: np.ndarray
    gripper_width: float

    def check(self) -> "ArmState":
        """Raise :class:`ArmError` unless every field is finite and of its shape."""
        for name, n in (("joint_pos", 7), ("joint_vel", 7), ("tool_pos", 3), ("tool_quat", 4), ("tool_vel", 6)):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (n,):
                raise ArmError(f"arm state {name} has shape {v.shape}, expected ({n},)")
            if not np.all(np.isfinite(v)):
                raise ArmError(f"arm state {name} is not finite: {v}; the arm's feedback is broken, stopping")
        if not np.isfinite(self.gripper_width) or not np.isfinite(self.time):
            raise ArmError(f"arm state time / gripper width not finite: {self.time}, {self.gripper_width}")
        return self

    def robot_obs(self) -> dict:
        """The ``robot`` entry of a rig observation (:mod:`qdp.perception.frames`)."""
        return {"ee_pos": np.array(self.tool_pos, dtype=np.float64), "ee_quat": np.array(self.tool_quat, dtype=np.float64),
                "ee_vel": np.array(self.tool_vel, dtype=np.float64),
                "gripper_width": np.array([self.gripper_width], dtype=np.float64),
                "joint_pos": np.array(self.joint_pos, dtype=np.float64),
                "joint_vel": np.array(self.joint_vel, dtype=np.float64)}


@dataclass(frozen=True)
class ToolCommand:
    """A streamed target: where the tool-centre point should be at the next tick, and the grip.

    Attributes:
        pos: ``(3,)`` m, base frame.
        rot: ``(3, 3)`` rotation matrix of the tool frame in the base frame.
        grip: ``> 0`` close (hold), ``<= 0`` open — the policies' action convention.
    """

    pos: np.ndarray
    rot: np.ndarray
    grip: float
    notes: tuple = field(default=())
    """What the safety layer changed (``"workspace"``, ``"step"``, ``"rotation"``), for the log."""

    @classmethod
    def from_action(cls, action) -> "ToolCommand":
        """From a policy's absolute action ``[x, y, z, r6 (6), grip]`` (:mod:`qdp.sim.env`)."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (10,):
            raise ValueError(f"a tool action is [x, y, z, r6 (6), grip] of shape (10,), got {a.shape}")
        return cls(a[:3].copy(), mat_from_rot6d(a[3:9]), float(a[9]))

    def action(self) -> np.ndarray:
        """The absolute ``(10,)`` action of this command."""
        return np.concatenate([np.asarray(self.pos, dtype=np.float64), rot6d_from_mat(self.rot), [float(self.grip)]])

    @property
    def quat(self) -> np.ndarray:
        return mat_to_quat(np.asarray(self.rot, dtype=np.float64))

    def finite(self) -> bool:
        return bool(np.all(np.isfinite(self.pos)) and np.all(np.isfinite(self.rot)) and np.isfinite(self.grip))

    @classmethod
    def hold(cls, state: ArmState, grip: float) -> "ToolCommand":
        """Stay where the tool is, with ``grip``."""
        return cls(np.array(state.tool_pos, dtype=np.float64), quat_to_mat(state.tool_quat), float(grip))


@runtime_checkable
class Arm(Protocol):
    """A robot arm streaming tool-pose targets (module docstring).

    Attributes:
        period_s: the control period the arm is driven at, s (0.1: 10 Hz).
        realtime: True on hardware (the loop's clock is the wall clock); False in simulation,
            where ``wait()`` advances the simulated clock by one period.
    """

    period_s: float
    realtime: bool

    def state(self) -> ArmState: ...

    def command(self, cmd: ToolCommand) -> None: ...

    def wait(self) -> None: ...

    def stop(self) -> None: ...


@runtime_checkable
class Rig(Protocol):
    """Calibrated, time-stamped cameras (module docstring): a
    :class:`~qdp.perception.frames.FrameSource` with the loop's clock and the planner's image."""

    cameras: tuple[str, ...]

    def read(self) -> FrameSet: ...

    def clock(self) -> float: ...

    def planner_frame(self, name: str): ...


__all__ = ["Arm", "ArmError", "ArmState", "Rig", "ToolCommand"]
