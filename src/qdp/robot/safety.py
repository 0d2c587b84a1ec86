"""The deployment's safety layer: what a command may do, and when the arm must stop.

Every command of the loop (:mod:`qdp.agent.deploy`) passes :class:`SafetyFilter` before it
reaches the arm:

* **workspace** — a tool target outside the configured box (robot base frame, m) is clipped
  into it, and the clip is reported (``ToolCommand.notes``, the log, the run's counters);
* **step / speed** — the target may lie at most ``max_speed * period`` from the tool's current
  position and turn at most ``max_rot_speed * period`` from its current orientation (larger steps
  are shortened along the same direction / rotation axis);
* **non-finite** — a command or an estimate with NaN / inf raises :class:`SafetyStop`.

The loop stops the arm (:meth:`~qdp.robot.base.Arm.stop`: hold, gripper left as it is — a held
leg is never dropped) on a :class:`~qdp.common.errors.SafeStop`: a frame older than
``max_frame_age_s`` or a camera that stops (:class:`~qdp.perception.frames.FrameError`), an arm
fault (:class:`~qdp.robot.base.ArmError`), a non-finite command or estimate; and on any
exception of the policy or the planner, and on Ctrl-C. The run also ends at ``max_decisions``
planner decisions and after ``max_time_s`` on the loop's clock.

The defaults are the simulator's workspace (:data:`qdp.sim.env.WORKSPACE_LIMITS`) and speeds
above what the trained skills command (measured in ``docs/deploy.md``) — set tighter ones for a
first run on hardware (``qdp deploy --max-speed``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from qdp.assembly.transforms import quat_to_mat
from qdp.common.errors import SafeStop
from qdp.perception.frames import DEFAULT_MAX_AGE_S
from qdp.robot.base import ArmState, ToolCommand


class SafetyStop(SafeStop):
    """A safety rule stopped the run (non-finite command or estimate, a limit)."""


@dataclass(frozen=True)
class SafetyConfig:
    """Limits of a deployment (module docstring).

    Attributes:
        workspace_min, workspace_max: ``(3,)`` corners of the box the tool target must stay in,
            robot base frame, m.
        max_speed: tool speed limit, m/s (the step limit is ``max_speed * period``).
        max_rot_speed: tool rotation speed limit, rad/s.
        max_frame_age_s: oldest camera frame the loop acts on, s.
        max_decisions: planner decisions per run.
        max_time_s: length of a run on the loop's clock, s.
        step_budget_s: wall-clock budget of one control step (10 Hz: 0.1 s); overruns are counted
            and logged.
    """

    workspace_min: tuple = (0.20, -0.45, 0.0)
    workspace_max: tuple = (0.80, 0.45, 0.50)
    max_speed: float = 0.6
    max_rot_speed: float = 5.0
    max_frame_age_s: float = DEFAULT_MAX_AGE_S
    max_decisions: int = 30
    max_time_s: float = 600.0
    step_budget_s: float = 0.1

    def __post_init__(self):
        lo, hi = np.asarray(self.workspace_min, float), np.asarray(self.workspace_max, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise ValueError(f"the workspace box needs (3,) corners with min < max, got {self.workspace_min}, "
                             f"{self.workspace_max}")
        for name in ("max_speed", "max_rot_speed", "max_frame_age_s", "max_time_s", "step_budget_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"safety limit {name} must be a positive number, got {v}")
        if self.max_decisions < 1:
            raise ValueError(f"max_decisions must be >= 1, got {self.max_decisions}")


@dataclass
class SafetyCounters:
    """How often each rule acted in a run (for the log and the run's summary)."""

    workspace: int = 0
    step: int = 0
    rotation: int = 0
    overruns: int = 0
    commands: int = 0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _rot_angle(R: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def _rot_power(R: np.ndarray, t: float) -> np.ndarray:
    """``R ** t`` (the rotation about the same axis by ``t`` times the angle), Rodrigues."""
    ang = _rot_angle(R)
    if ang < 1e-12:
        return np.eye(3)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    n = np.linalg.norm(w)
    if n < 1e-9:  # a half turn: the axis from the symmetric part
        B = (R + np.eye(3)) / 2.0
        axis = B[:, int(np.argmax(np.diag(B)))]
        axis = axis / np.linalg.norm(axis)
    else:
        axis = w / n
    a = ang * t
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


@dataclass
class SafetyFilter:
    """Applies :class:`SafetyConfig` to each command (module docstring)."""

    config: SafetyConfig = field(default_factory=SafetyConfig)
    period_s: float = 0.1
    counters: SafetyCounters = field(default_factory=SafetyCounters)

    def filter(self, cmd: ToolCommand, state: ArmState) -> ToolCommand:
        """The command the arm may execute from ``state``; raises :class:`SafetyStop` on a
        non-finite command."""
        if not cmd.finite():
            raise SafetyStop(f"the policy commanded a non-finite target (pos {np.asarray(cmd.pos).tolist()}, grip "
                             f"{cmd.grip}); stopping the arm")
        c = self.config
        notes = list(cmd.notes)
        pos = np.asarray(cmd.pos, dtype=np.float64)
        clipped = np.clip(pos, c.workspace_min, c.workspace_max)
        if np.any(clipped != pos):
            notes.append("workspace")
            self.counters.workspace += 1
            pos = clipped
        cur = np.asarray(state.tool_pos, dtype=np.float64)
        d = pos - cur
        max_step = c.max_speed * self.period_s
        dist = float(np.linalg.norm(d))
        if dist > max_step:
            pos = cur + d * (max_step / dist)
            notes.append("step")
            self.counters.step += 1
        R_cur = quat_to_mat(state.tool_quat)
        R = np.asarray(cmd.rot, dtype=np.float64)
        dR = R_cur.T @ R
        ang = _rot_angle(dR)
        max_rot = c.max_rot_speed * self.period_s
        if ang > max_rot:
            R = R_cur @ _rot_power(dR, max_rot / ang)
            notes.append("rotation")
            self.counters.rotation += 1
        self.counters.commands += 1
        return ToolCommand(pos, R, float(cmd.grip), tuple(notes))


def check_estimate(est: dict | None) -> None:
    """Raise :class:`SafetyStop` when an estimate of the low level (``{name: array}``) is not finite."""
    if not est:
        return
    for k, v in est.items():
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            continue
        if not np.all(np.isfinite(a)):
            raise SafetyStop(f"the low level's estimate {k!r} is not finite ({a.ravel()[:6].tolist()}...); "
                             "stopping rather than acting on it")


__all__ = ["SafetyConfig", "SafetyCounters", "SafetyFilter", "SafetyStop", "check_estimate"]
