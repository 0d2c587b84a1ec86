"""Screw: re-grasp the engaged leg, turn it while pressing down, release, turn back, until seated."""

from __future__ import annotations

from enum import Enum, auto

import numpy as np

from qdp.assembly import predicates as P
from qdp.assembly.transforms import quat_to_mat, rot_z, wrap_angle, yaw_of
from qdp.expert.machine import R_DOWN, SkillMachine, pose_of


class Screw(SkillMachine):
    """Re-grasp the engaged leg, turn it while pressing down, release, turn back; repeat
    until it is assembled."""

    class Phase(Enum):
        APPROACH = auto()
        DESCEND = auto()
        CLOSE = auto()
        TURN = auto()
        OPEN = auto()
        RAISE = auto()
        BACK_OFF = auto()
        DONE = auto()

    _yaw_final: float | None = None  # a split wrist turn's final yaw, while its halfway yaw is the goal

    def _screw_point(self, obs) -> np.ndarray:
        """The grasp point, raised where needed so the pads stay clear of the tabletop as the
        leg sinks."""
        g = self._grasp_point(obs)
        top = pose_of(obs["parts"][self.spec.part_id(self.spec.base)])
        face = top[2, 3] + self.spec.parts[self.spec.part_id(self.spec.base)].half_extents[1]
        g[2] = max(g[2], face + self.cfg.pad_below_tcp + self.cfg.screw.pad_clearance)
        return g

    def _screw_yaw(self, obs) -> float:
        """Grasp yaw whose turn keeps wrist joint 7 inside its range (yaw = const - q7).

        The yaw is unwrapped: ``yaw - yaw_now`` is the turn the wrist must make to get there,
        which may exceed half a turn (wrist 7 near a limit after the insertion); see
        :meth:`_yaw_goal`."""
        T = pose_of(obs["parts"][self.part])
        yaw_now = yaw_of(quat_to_mat(obs["robot"]["ee_quat"]) @ R_DOWN.T)
        q7 = float(obs["robot"]["joint_pos"][-1])
        leg_yaw = yaw_of(T[:3, :3])
        options = []
        for k in range(-4, 5):
            yaw = yaw_now + wrap_angle(leg_yaw - yaw_now, np.pi / 2) + k * np.pi / 2
            q7_at = q7 - (yaw - yaw_now)
            q7_after = q7_at - self.cfg.screw_turn
            if abs(q7_at) < self.cfg.screw.q7_limit and abs(q7_after) < self.cfg.screw.q7_limit:
                options.append((abs(yaw - yaw_now), yaw))
        return float(min(options)[1]) if options else float(yaw_now + wrap_angle(leg_yaw - yaw_now, np.pi / 2))

    def _yaw_goal(self, obs, yaw: float) -> np.ndarray:
        """Goal rotation for grasp yaw ``yaw`` (unwrapped, from :meth:`_screw_yaw`).

        Commands rotate towards a goal the short way. A wrist turn of more than
        ``ScrewTuning.max_direct_turn`` (it can reach 180 degrees and beyond when wrist joint 7
        sits near its limit) would then go the wrong way round, into the limit: the hand stops
        short, and the next screw turn, aimed from the yaw it never reached, turns the leg
        *out* -- under a thread that honestly unscrews, out past the thread's start. Such a turn
        is split: the goal is the halfway yaw first and the final one once the command has
        passed it (:meth:`_advance_yaw`)."""
        yaw_now = yaw_of(quat_to_mat(obs["robot"]["ee_quat"]) @ R_DOWN.T)
        d = yaw - yaw_now
        self._yaw_final = None
        if abs(d) > self.cfg.screw.max_direct_turn:
            self._yaw_final = yaw
            yaw = yaw_now + d / 2.0
        return rot_z(yaw) @ R_DOWN

    def _advance_yaw(self) -> None:
        """Switch a split wrist turn's goal to its final yaw once the command reaches the
        halfway yaw (see :meth:`_yaw_goal`)."""
        if self._yaw_final is None or self.cmd_R is None or self.goal is None:
            return
        E = self.goal.R @ self.cmd_R.T
        if np.arccos(np.clip((np.trace(E) - 1.0) / 2.0, -1.0, 1.0)) <= self.cfg.max_turn:
            self.goal.R = rot_z(self._yaw_final) @ R_DOWN
            self._yaw_final = None

    def _assembled(self, obs) -> bool:
        """Screwed *tight*: inside the assembly tolerance and turned to within 8 degrees of
        the seated orientation. The tolerance alone (20 degrees) is met a quarter turn before
        the leg seats; a leg left there drifts out of it while later legs are screwed."""
        st = P.scene_state_from_obs(obs)
        if not P.screwed(self.spec, st, self.part, self.contact):
            return False
        return P.seated_alignment(self.spec, st, self.part, self.contact) >= self.cfg.screw.seated_cos

    def update(self, obs: dict) -> None:
        Ph, c = self.Phase, self.cfg.screw
        ee = obs["robot"]["ee_pos"]
        R_now = quat_to_mat(obs["robot"]["ee_quat"])
        if self.phase is None:
            self._yaw = self._screw_yaw(obs)
            g = self._screw_point(obs)
            self._enter(Ph.APPROACH, g + [0, 0, c.approach_above], self._yaw_goal(obs, self._yaw), -1.0,
                        timeout=c.approach_timeout)
            return
        if self.phase in (Ph.APPROACH, Ph.DESCEND):
            self._advance_yaw()
        if self.phase in (Ph.OPEN, Ph.RAISE, Ph.APPROACH) and self._assembled(obs):
            self._enter(Ph.BACK_OFF, ee + [0, 0, c.back_off], R_now, -1.0, timeout=c.back_off_timeout)
            return
        if self.phase == Ph.APPROACH and self._phase_over(obs):
            R_goal = self.goal.R if self._yaw_final is None else rot_z(self._yaw_final) @ R_DOWN
            self._yaw_final = None
            self._enter(Ph.DESCEND, self._screw_point(obs), R_goal, -1.0, timeout=c.descend_timeout,
                        threshold=c.descend_threshold)
        elif self.phase == Ph.DESCEND and self._phase_over(obs):
            self._enter(Ph.CLOSE, self._screw_point(obs), self.goal.R, 1.0, timeout=c.close_steps, threshold=0.0)
        elif self.phase == Ph.CLOSE and self._timed_out():
            if int(obs["engaged"][self.contact]) != self.part:
                self.failed = self.finished = True
                self._enter(Ph.DONE, ee, R_now, -1.0)
                return
            g = self._screw_point(obs)
            press = min(self.cfg.screw_press, max(self._grasp_point(obs)[2] - g[2] + self.cfg.screw_press, c.min_press))
            self._enter(Ph.TURN, g - [0, 0, press], rot_z(self._yaw + self.cfg.screw_turn) @ R_DOWN,
                        1.0, timeout=c.turn_timeout)
        elif self.phase == Ph.TURN and self._phase_over(obs):
            self._enter(Ph.OPEN, ee, R_now, -1.0, timeout=c.open_steps, threshold=0.0)
        elif self.phase == Ph.OPEN and self._timed_out():
            self._enter(Ph.RAISE, ee + [0, 0, c.raise_height], R_now, -1.0, timeout=c.raise_timeout,
                        threshold=c.raise_threshold)
        elif self.phase == Ph.RAISE and self._phase_over(obs):
            self.retries += 1
            if self.retries > c.max_cycles:
                self.failed = self.finished = True
                self._enter(Ph.DONE, ee, R_now, -1.0)
                return
            self._yaw = self._screw_yaw(obs)
            g = self._screw_point(obs)
            self._enter(Ph.APPROACH, g + [0, 0, c.reapproach_above], self._yaw_goal(obs, self._yaw), -1.0,
                        timeout=c.reapproach_timeout)
        elif self.phase == Ph.BACK_OFF and self._phase_over(obs):
            self._enter(Ph.DONE, ee, R_now, -1.0)
            self.finished = True
