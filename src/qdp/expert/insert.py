"""Insert: carry the grasped leg over its hole, align, lower the peg until the thread catches."""

from __future__ import annotations

from enum import Enum, auto

import numpy as np

from qdp.assembly.transforms import make_pose, quat_to_mat
from qdp.expert.machine import SkillMachine, pose_of


class Insert(SkillMachine):
    """Carry the grasped leg over the hole with its axis along the hole's, align, lower the
    peg onto the thread entry until the thread catches, release and back off."""

    class Phase(Enum):
        RISE = auto()
        ABOVE = auto()
        ALIGN = auto()
        LOWER = auto()
        RELEASE = auto()
        BACK_OFF = auto()
        DONE = auto()

    def _peg_end(self, T_leg: np.ndarray) -> np.ndarray:
        leg = self.spec.parts[self.part]
        return T_leg[:3, 3] - (leg.half_extents[1] - leg.bbox_center[1]) * T_leg[:3, 1]

    def _tool_goal(self, obs, height: float):
        """Tool pose that puts the peg end ``height`` above the hole face, leg axis along the
        hole axis, keeping the grip (tool-to-leg pose) as it is now."""
        T_ee = make_pose(obs["robot"]["ee_pos"], quat_to_mat(obs["robot"]["ee_quat"]))
        T_leg = pose_of(obs["parts"][self.part])
        hole = pose_of(obs["contacts"][self.contact])
        axis = hole[:3, 1]
        # Leg orientation: its axis on the hole's, yaw as close to the current as possible.
        y = axis
        x0 = T_leg[:3, 0] - (T_leg[:3, 0] @ y) * y
        if np.linalg.norm(x0) < 1e-6:
            x0 = np.cross(y, [0.0, 0.0, 1.0])
        x = x0 / np.linalg.norm(x0)
        R_leg = np.stack([x, y, np.cross(x, y)], axis=1)
        leg = self.spec.parts[self.part]
        end = leg.half_extents[1] - leg.bbox_center[1]
        T_leg_goal = make_pose(hole[:3, 3] + axis * (height + end), R_leg)
        T_goal = T_leg_goal @ np.linalg.inv(np.linalg.inv(T_ee) @ T_leg)
        return T_goal[:3, 3], T_goal[:3, :3]

    def update(self, obs: dict) -> None:
        Ph, c = self.Phase, self.cfg.insert
        ee = obs["robot"]["ee_pos"]
        leg, hole = self.part, self.contact
        engaged = int(obs["engaged"][hole]) == leg
        if self.phase is None:
            self._enter(Ph.RISE, [ee[0], ee[1], max(ee[2], self.cfg.safe_z)], quat_to_mat(obs["robot"]["ee_quat"]), 1.0, noisy=True)
            return
        if engaged and self.phase in (Ph.RISE, Ph.ABOVE, Ph.ALIGN, Ph.LOWER):
            self.action_noise = False
            self._enter(Ph.RELEASE, ee, self.goal.R, -1.0, timeout=c.release_steps, threshold=0.0)
            return
        if self.phase == Ph.RISE and self._phase_over(obs):
            pos, R = self._tool_goal(obs, c.above_height)
            self._enter(Ph.ABOVE, pos, R, 1.0, timeout=c.above_timeout, noisy=True)
        elif self.phase == Ph.ABOVE and self._phase_over(obs):
            self.action_noise = False  # the noisy transport is over; align precisely
            pos, R = self._tool_goal(obs, c.align_height)
            self._enter(Ph.ALIGN, pos, R, 1.0, timeout=c.align_timeout, threshold=c.align_threshold)
        elif self.phase == Ph.ALIGN:
            if self.k % c.regrip_every == 0:  # re-measure the grip: the leg may have slipped in the fingers
                pos, R = self._tool_goal(obs, c.align_height)
                self.goal.pos, self.goal.R = pos, R
            T_leg = pose_of(obs["parts"][leg])
            h = pose_of(obs["contacts"][hole])
            lateral = self._peg_end(T_leg) - h[:3, 3]
            lateral -= (lateral @ h[:3, 1]) * h[:3, 1]
            if np.linalg.norm(lateral) < c.aligned_lateral or self._timed_out():
                pos, R = self._tool_goal(obs, c.lower_height)
                self._enter(Ph.LOWER, pos, R, 1.0, timeout=c.lower_timeout, threshold=0.0, speed=c.lower_speed)
        elif self.phase == Ph.LOWER:
            if self._timed_out():
                self.retries += 1
                if self.retries > self.cfg.max_retries:
                    self.failed = self.finished = True
                    self._enter(Ph.DONE, ee, self.goal.R, 1.0)
                    return
                pos, R = self._tool_goal(obs, c.retry_height)
                self._enter(Ph.ALIGN, pos, R, 1.0, timeout=c.align_timeout, threshold=c.align_threshold)
        elif self.phase == Ph.RELEASE and self._timed_out():
            self._enter(Ph.BACK_OFF, ee + [0, 0, c.back_off], self.goal.R, -1.0, timeout=c.back_off_timeout)
        elif self.phase == Ph.BACK_OFF and self._phase_over(obs):
            self._enter(Ph.DONE, ee, self.goal.R, -1.0)
            self.finished = True
