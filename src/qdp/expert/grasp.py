"""Grasp: pick a leg from above, fingers where the other parts leave them room."""

from __future__ import annotations

from enum import Enum, auto

import numpy as np

from qdp.assembly import predicates as P
from qdp.assembly.transforms import quat_to_mat, rot_z, wrap_angle, yaw_of
from qdp.expert.grasp_geometry import CLEARANCE_WANTED, grasp_options
from qdp.expert.machine import R_DOWN, SkillMachine


class Grasp(SkillMachine):
    """Pick a leg from above at the middle of its body, fingers on the pair of faces with
    the most clearance from the other parts, and lift it."""

    class Phase(Enum):
        RISE = auto()
        ABOVE = auto()
        DESCEND = auto()
        CLOSE = auto()
        LIFT = auto()
        REOPEN = auto()
        DONE = auto()

    def _grasp_yaw(self, obs) -> float:
        """Tool yaw for the grasp (:func:`grasp_options`): the smallest offset from
        face-aligned that leaves the closing fingers ``CLEARANCE_WANTED`` of room, the smaller
        wrist turn between equal ones; where none does, the one with the most room."""
        yaw_now = yaw_of(quat_to_mat(obs["robot"]["ee_quat"]) @ R_DOWN.T)
        options = grasp_options(self.spec, obs["parts"], self.part, pad_below=self.cfg.pad_below_tcp,
                                sweep=self.cfg.finger_sweep)
        ok = [o for o in options if o[0] >= CLEARANCE_WANTED]
        if ok:
            yaw = min(ok, key=lambda o: (round(abs(o[1]), 6), abs(float(wrap_angle(o[2] - yaw_now)))))[2]
        else:
            yaw = max(options, key=lambda o: o[0])[2]
        return float(yaw_now + wrap_angle(yaw - yaw_now))

    def update(self, obs: dict) -> None:
        Ph, c = self.Phase, self.cfg.grasp
        ee = obs["robot"]["ee_pos"]
        if self.phase is None or self.phase == Ph.REOPEN and self._phase_over(obs):
            self._enter(Ph.RISE, [ee[0], ee[1], max(ee[2], self.cfg.safe_z)], quat_to_mat(obs["robot"]["ee_quat"]), -1.0, noisy=True)
            return
        if self.phase == Ph.RISE and self._phase_over(obs):
            self._yaw = self._grasp_yaw(obs)
            g = self._grasp_point(obs)
            self._enter(Ph.ABOVE, [g[0], g[1], self.cfg.safe_z], rot_z(self._yaw) @ R_DOWN, -1.0, timeout=c.above_timeout, noisy=True)
        elif self.phase == Ph.ABOVE and self._phase_over(obs):
            g = self._grasp_point(obs)
            self._enter(Ph.DESCEND, g, rot_z(self._yaw) @ R_DOWN, -1.0, timeout=c.descend_timeout,
                        threshold=c.descend_threshold)
        elif self.phase == Ph.DESCEND and self._phase_over(obs):
            self._enter(Ph.CLOSE, ee, self.goal.R, 1.0, timeout=c.close_steps, threshold=0.0)
        elif self.phase == Ph.CLOSE and self._timed_out():
            width = float(np.ravel(obs["robot"]["gripper_width"])[0])
            hw = 2 * self.spec.parts[self.part].half_extents[0]
            if width < hw - c.width_slack or not np.all(obs["finger_contact"][self.part]):
                self._retry(obs)
                return
            self._enter(Ph.LIFT, [ee[0], ee[1], self.cfg.safe_z], self.goal.R, 1.0, timeout=c.lift_timeout)
        elif self.phase == Ph.LIFT:
            st = P.scene_state_from_obs(obs)
            lifted = P.grasped(self.spec, st, self.part)
            if self._phase_over(obs):
                if lifted:
                    self._enter(Ph.DONE, ee, self.goal.R, 1.0)
                    self.finished = True
                else:
                    self._retry(obs)

    def _retry(self, obs) -> None:
        self.retries += 1
        ee = obs["robot"]["ee_pos"]
        if self.retries > self.cfg.max_retries:
            self.failed = self.finished = True
            self._enter(self.Phase.DONE, ee, quat_to_mat(obs["robot"]["ee_quat"]), -1.0)
            return
        c = self.cfg.grasp
        self._enter(self.Phase.REOPEN, ee + [0, 0, c.reopen_rise], quat_to_mat(obs["robot"]["ee_quat"]), -1.0,
                    timeout=c.reopen_timeout)
