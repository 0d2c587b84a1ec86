"""A hard-coded motion that grasps a leg, inserts it and screws it in (no learning, no FSM).

It plays a fixed sequence of timed segments -- pre-grasp, descend, close, lift, carry over
the hole, lower onto the thread entry, then screw cycles (grasp, turn 95 degrees while pressing
down, release, turn back) -- whose targets are computed from the privileged part poses when
each segment starts. It has no error checks or thresholds: it is not an expert, only a fixed, repeatable load for
``sim_speed.py`` (which imports it from beside itself; it uses public qdp APIs only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qdp.assembly.furniture import FurnitureSpec
from qdp.assembly.transforms import make_pose, quat_to_mat, rot6d_action, rot_z, wrap_angle, yaw_of

R_DOWN = np.diag([1.0, -1.0, -1.0])  # tool z axis pointing down, fingers closing along world y
GRASP_ABOVE_ORIGIN = 0.015  # m: tool centre above the leg frame's origin when grasping
SCREW_TURN = -(np.pi / 2 + np.pi / 36)  # FurnitureBench's re-grasp turn


@dataclass
class Segment:
    name: str
    steps: int
    pos: np.ndarray
    yaw: float
    grip: float


def _pose_of(obs_row: np.ndarray) -> np.ndarray:
    return make_pose(obs_row[:3], quat_to_mat(obs_row[3:7]))


def _leg_grip_yaw(T_leg: np.ndarray, reference: float = 0.0) -> float:
    """Tool yaw that puts the fingers on a pair of the leg's faces, nearest ``reference``."""
    yaw = yaw_of(T_leg[:3, :3])
    return float(reference + wrap_angle(yaw - reference, np.pi / 2))


class HardcodedScrewMotion:
    """Plays the motion for one leg into one hole; :meth:`act` maps an observation to an
    absolute ``(10,)`` action.

    Args:
        spec: the furniture.
        leg: part id of the leg.
        hole: contact id of the hole.
        max_cycles: screw cycles before it stops turning.
    """

    def __init__(self, spec: FurnitureSpec, leg: int, hole: int, max_cycles: int = 12):
        self.spec, self.leg, self.hole = spec, leg, hole
        self.max_cycles = max_cycles
        self.reset()

    def reset(self) -> None:
        self.queue: list[str] = ["pregrasp", "descend", "close", "lift", "carry", "lower", "settle"]
        self.queue += ["regrasp", "close", "turn", "release", "unturn"] * self.max_cycles
        self.segment: Segment | None = None
        self.k = 0
        self.phase = ""
        self._grip_yaw = 0.0
        self._tcp_in_leg: np.ndarray | None = None

    def _plan(self, name: str, obs: dict) -> Segment:
        T_leg = _pose_of(obs["parts"][self.leg])
        hole = _pose_of(obs["contacts"][self.hole])
        ee = obs["robot"]["ee_pos"]
        above = T_leg[:3, 3] + np.array([0, 0, GRASP_ABOVE_ORIGIN])
        if name == "pregrasp":
            # Fingers close along world x: the legs stand in a row along y, so this keeps the
            # open fingers clear of the neighbouring legs.
            self._grip_yaw = _leg_grip_yaw(T_leg, reference=np.pi / 2)
            return Segment(name, 15, above + [0, 0, 0.12], self._grip_yaw, -1)
        if name == "descend":
            return Segment(name, 12, above, self._grip_yaw, -1)
        if name == "close":
            return Segment(name, 6, self.segment.pos.copy(), self.segment.yaw, 1)
        if name == "lift":
            return Segment(name, 10, ee + [0, 0, 0.15], self._grip_yaw, 1)
        # Leg carried: keep the tool-to-peg offset measured now.
        leg = self.spec.parts[self.leg]
        peg_end = T_leg[:3, 3] - (leg.half_extents[1] - leg.bbox_center[1]) * T_leg[:3, 1]
        offset = ee - peg_end
        if name == "carry":
            return Segment(name, 18, hole[:3, 3] + offset + [0, 0, 0.03], self._grip_yaw, 1)
        if name == "lower":
            return Segment(name, 12, hole[:3, 3] + offset + [0, 0, -0.008], self._grip_yaw, 1)
        if name == "settle":
            return Segment(name, 4, hole[:3, 3] + offset + [0, 0, -0.010], self._grip_yaw, -1)
        if name == "regrasp":
            self._grip_yaw = _leg_grip_yaw(T_leg, reference=0.0)
            return Segment(name, 6, above, self._grip_yaw, -1)
        if name == "turn":
            return Segment(name, 10, above + [0, 0, -0.005], self._grip_yaw + SCREW_TURN, 1)
        if name == "release":
            return Segment(name, 4, ee + [0, 0, 0.003], self.segment.yaw, -1)
        if name == "unturn":
            return Segment(name, 6, ee + [0, 0, 0.01], self._grip_yaw, -1)
        raise KeyError(name)

    def act(self, obs: dict) -> np.ndarray:
        if self.segment is None or self.k >= self.segment.steps:
            if not self.queue:
                name = "hold"
                self.segment = Segment(name, 1, obs["robot"]["ee_pos"] + [0, 0, 0.0], self._grip_yaw, -1)
            else:
                self.segment = self._plan(self.queue.pop(0), obs)
            self.k = 0
            self._start = obs["robot"]["ee_pos"].copy()
            self._start_yaw = yaw_of(quat_to_mat(obs["robot"]["ee_quat"]) @ R_DOWN.T)
        seg = self.segment
        self.phase = seg.name
        self.k += 1
        a = min(1.0, self.k / max(1, seg.steps - 2))
        pos = (1 - a) * self._start + a * seg.pos
        yaw = self._start_yaw + a * float(wrap_angle(seg.yaw - self._start_yaw)) if seg.name != "turn" \
            else self._start_yaw + a * (seg.yaw - self._start_yaw)
        return rot6d_action(pos, rot_z(yaw) @ R_DOWN, seg.grip)

    @property
    def finished(self) -> bool:
        return not self.queue and self.segment is not None and self.k >= self.segment.steps
