"""The scripted expert: one finite-state machine per skill.

Each skill is a small machine whose states are an :class:`enum.Enum`; a state sets a goal
(tool-centre pose and gripper) and ends when the measured pose error is under a threshold or
after a time-out, FurnitureBench-style. The commanded pose moves towards the goal at a bounded
speed, so actions are smooth. Goals are computed from the privileged state in the observation
(part poses, holes, finger contacts), so a machine picks up from whatever state the previous
skill -- or a perturbation -- left.

Noise, as in FurnitureBench's scripted expert (REFERENCE.md): each gross-motion goal gets
N(0, 3 mm) in position and N(0, 3 deg) in yaw; during insertion, with probability 0.5 per
episode, actions get N(0, 5 mm) and N(0, 5 deg). Fine contact phases (aligning over the hole,
lowering the peg, closing on a part, turning) get no target noise: 3 mm of noise on a hole with
1.5 mm clearance would make insertion a lottery rather than a demonstration.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, auto

import numpy as np

from qdp.assembly import predicates as P
from qdp.assembly.furniture import FurnitureSpec
from qdp.assembly.transforms import make_pose, quat_to_mat, rot_z, wrap_angle, yaw_of

R_DOWN = np.diag([1.0, -1.0, -1.0])  # tool z down; fingers close along the tool's y axis


@dataclass(frozen=True)
class ExpertConfig:
    """Tuning of the scripted expert (metres, radians, control steps).

    Attributes:
        safe_z: tool-centre height for moves over the parts (finger tips clear standing legs).
        max_step: largest commanded translation per control step (0.1 s).
        max_turn: largest commanded rotation per control step.
        pos_threshold: L1 position error that ends a motion state.
        yaw_threshold: yaw error that ends a motion state.
        timeout: steps after which a state ends anyway (FurnitureBench: 25).
        push_z: tool-centre height while pushing the tabletop (pads 5 mm above the table).
        grasp_above: tool centre above a leg's frame origin when grasping (its body's middle).
        target_noise_pos / target_noise_rot: std of the per-state goal noise.
        insert_noise_prob / insert_noise_pos / insert_noise_rot: insertion action noise.
        screw_turn: wrist turn per screw cycle (FurnitureBench: -(pi/2 + pi/36)).
        screw_press: how far the goal is pushed down while turning.
        max_retries: re-attempts of a failed grasp or insertion before giving up.
    """

    safe_z: float = 0.22
    max_step: float = 0.025
    max_turn: float = 0.25
    pos_threshold: float = 0.006
    yaw_threshold: float = np.deg2rad(4.0)
    timeout: int = 25
    push_z: float = 0.048
    grasp_above: float = 0.015
    target_noise_pos: float = 0.003
    target_noise_rot: float = np.deg2rad(3.0)
    insert_noise_prob: float = 0.5
    insert_noise_pos: float = 0.005
    insert_noise_rot: float = np.deg2rad(5.0)
    screw_turn: float = -(np.pi / 2 + np.pi / 36)
    screw_press: float = 0.005
    max_retries: int = 3


@dataclass
class _Goal:
    pos: np.ndarray
    R: np.ndarray
    grip: float
    timeout: int
    threshold: float
    speed: float


def _pose(row: np.ndarray) -> np.ndarray:
    return make_pose(row[:3], quat_to_mat(row[3:7]))


class SkillMachine:
    """Base class: goal bookkeeping, bounded-speed commands, time-outs, noise."""

    Phase: type[Enum]

    def __init__(self, spec: FurnitureSpec, part: int, contact: int, cfg: ExpertConfig,
                 rng: np.random.Generator, action_noise: bool = False):
        self.spec, self.part, self.contact, self.cfg, self.rng = spec, part, contact, cfg, rng
        self.action_noise = action_noise
        self.phase: Enum | None = None
        self.k = 0
        self.goal: _Goal | None = None
        self.cmd_pos: np.ndarray | None = None
        self.cmd_R: np.ndarray | None = None
        self.finished = False
        self.failed = False
        self.retries = 0
        self.history: list[str] = []

    # -- helpers ---------------------------------------------------------------
    def _enter(self, phase: Enum, pos, R, grip: float, timeout: int | None = None,
               threshold: float | None = None, noisy: bool = False, speed: float | None = None) -> None:
        pos = np.asarray(pos, dtype=np.float64).copy()
        R = np.asarray(R, dtype=np.float64)
        if noisy:
            pos = pos + self.rng.normal(0.0, self.cfg.target_noise_pos, 3)
            R = rot_z(self.rng.normal(0.0, self.cfg.target_noise_rot)) @ R
        self.phase = phase
        self.history.append(phase.name)
        self.k = 0
        self.goal = _Goal(pos, R, grip, timeout or self.cfg.timeout,
                          self.cfg.pos_threshold if threshold is None else threshold,
                          self.cfg.max_step if speed is None else speed)

    def _reached(self, obs: dict) -> bool:
        g = self.goal
        ee = obs["robot"]["ee_pos"]
        R = quat_to_mat(obs["robot"]["ee_quat"])
        yaw_err = abs(float(wrap_angle(yaw_of(R @ R_DOWN.T) - yaw_of(g.R @ R_DOWN.T))))
        return float(np.abs(ee - g.pos).sum()) < g.threshold and yaw_err < self.cfg.yaw_threshold

    def _timed_out(self) -> bool:
        return self.k >= self.goal.timeout

    def _phase_over(self, obs: dict) -> bool:
        return self._reached(obs) or self._timed_out()

    def _command(self, obs: dict) -> np.ndarray:
        from qdp.sim.env import rot6d_action

        g = self.goal
        if self.cmd_pos is None:
            self.cmd_pos = obs["robot"]["ee_pos"].copy()
            self.cmd_R = quat_to_mat(obs["robot"]["ee_quat"])
        d = g.pos - self.cmd_pos
        n = np.linalg.norm(d)
        self.cmd_pos = g.pos.copy() if n <= g.speed else self.cmd_pos + d * (g.speed / n)
        self.cmd_R = _rotate_towards(self.cmd_R, g.R, self.cfg.max_turn)
        pos, R = self.cmd_pos, self.cmd_R
        if self.action_noise:
            pos = pos + self.rng.normal(0.0, self.cfg.insert_noise_pos, 3)
            R = rot_z(self.rng.normal(0.0, self.cfg.insert_noise_rot)) @ R
        return rot6d_action(pos, R, g.grip)

    def step(self, obs: dict) -> np.ndarray:
        """One control step: advance the machine on ``obs`` and return the action."""
        self.k += 1
        self.update(obs)
        return self._command(obs)

    def update(self, obs: dict) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    # -- shared geometry -------------------------------------------------------
    def _tool_yaw_for_faces(self, part_yaw: float, reference: float) -> float:
        """Tool yaw putting the fingers on a pair of faces of a square part, nearest ``reference``."""
        return float(reference + wrap_angle(part_yaw - reference, np.pi / 2))


def _entry_point(poly: np.ndarray, origin: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
    """First point where the line ``origin + t * direction`` enters the convex polygon
    ``poly`` (corners in any order), or None if it misses."""
    centre = poly.mean(axis=0)
    order = np.argsort(np.arctan2(poly[:, 1] - centre[1], poly[:, 0] - centre[0]))
    poly = poly[order]
    ts = []
    for k in range(len(poly)):
        a, b = poly[k], poly[(k + 1) % len(poly)]
        e = b - a
        den = direction[0] * (-e[1]) - direction[1] * (-e[0])
        if abs(den) < 1e-12:
            continue
        rhs = a - origin
        t = (rhs[0] * (-e[1]) - rhs[1] * (-e[0])) / den
        u = (direction[0] * rhs[1] - direction[1] * rhs[0]) / den
        if 0.0 <= u <= 1.0:
            ts.append(t)
    if not ts:
        return None
    return origin + min(ts) * direction


def _rotate_towards(R: np.ndarray, R_goal: np.ndarray, max_angle: float) -> np.ndarray:
    """``R`` rotated towards ``R_goal`` by at most ``max_angle`` (about the connecting axis)."""
    E = R_goal @ R.T
    c = np.clip((np.trace(E) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(c))
    if angle <= max_angle or angle < 1e-9:
        return R_goal.copy()
    w = np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    n = np.linalg.norm(w)
    if n < 1e-9:  # 180 degrees: any perpendicular axis; yaw about z is the natural one here
        axis = np.array([0.0, 0.0, 1.0])
    else:
        axis = w / n
    from qdp.assembly.transforms import axis_angle_to_quat

    return quat_to_mat(axis_angle_to_quat(axis, max_angle)) @ R


# =============================================================================== stabilize
class Stabilize(SkillMachine):
    """Push the tabletop into the fixture corner: first forwards against the long front wall
    (which squares it), then sideways along that wall into the corner. Each push starts from a
    point on the face where the closed fingers come down clear of the standing legs (the hand
    itself is 45 mm above the tool centre, above the legs)."""

    class Phase(Enum):
        RISE = auto()
        ABOVE = auto()
        LOWER = auto()
        PUSH = auto()
        CLEAR = auto()
        DONE = auto()

    # (push direction, bias towards the other wall): forwards, then sideways into the corner.
    PUSHES = ((np.array([1.0, 0.0]), np.array([0.0, 0.0])), (np.array([0.0, 1.0]), np.array([0.25, 0.0])))
    # Used instead of a forward push whose fingers would land on a leg, or that stalled: press
    # the face looking away from the side wall and drag the tabletop forwards by friction.
    DRAG = (np.array([0.0, 1.0]), np.array([1.0, 0.0]))
    FINGERS_HALF_ALONG = 0.03  # m, half-extent of the closed fingers along the push
    FINGERS_HALF_ACROSS = 0.035

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.push_index = 0
        self.rounds = 0
        self.clearance = 0.0
        self._drag = False

    def _top(self, obs):
        T = _pose(obs["parts"][self.part])
        return T

    FINGER_FRONT = 0.024  # m, closed fingers' front ahead of the tool centre along the push

    def _push_plan(self, obs):
        """Start point, direction, tool yaw and goal of the next push.

        Lanes run parallel to the push direction, offset sideways from the tabletop's centre;
        the first lane whose start point (45 mm before the tabletop's outline) is clear of the
        legs is taken. The goal puts the fingers' front 5 mm past where the tabletop's face
        will be once it sits against the wall.
        """
        d2, bias = self.DRAG if self._drag else self.PUSHES[self.push_index]
        T = self._top(obs)
        H = self.spec.parts[self.part].half_extents[0]
        direction = np.array([d2[0] + bias[0], d2[1] + bias[1], 0.0])
        direction /= np.linalg.norm(direction)
        perp = np.array([-direction[1], direction[0], 0.0])
        corners = np.array([T[:3, 3] + H * (sx * T[:3, 0] + sz * T[:3, 2]) for sx in (-1, 1) for sz in (-1, 1)])
        c = T[:3, 3].copy()
        chosen, best = None, -np.inf
        offsets = (0.0, 0.02, -0.02, 0.04, -0.04, 0.06, -0.06)
        psi = float(wrap_angle(yaw_of(T[:3, :3]), np.pi / 2))
        if abs(psi) > np.deg2rad(1.5):
            # A tabletop jammed askew between the walls turns flush only under a torque: push
            # off-centre, on the side that turns it back. With the lane offset along
            # perp = z x direction, a push gives tau_z = -offset * F, clockwise for offset > 0.
            sgn = np.sign(psi)
            offsets = (0.06 * sgn, 0.045 * sgn, 0.03 * sgn) + offsets
        for off in offsets:
            lane = c + perp * off
            entry = _entry_point(corners[:, :2], lane[:2], direction[:2])
            if entry is None:
                continue
            start = np.array([entry[0], entry[1], self.cfg.push_z]) - direction * 0.045
            clearance = self._lane_clearance(obs, start, direction)
            if clearance >= 0.0:
                chosen, best = start, clearance
                break
            if clearance > best:
                chosen, best = start, clearance
        tgt = obs["stabilize_target"][:3]
        if self._drag:
            # Press 15 mm into the face (the wall holds it) and move forwards as far as the
            # tabletop still has to go, +1 cm.
            along = max(float((tgt[:2] - chosen[:2]) @ d2) - H - self.FINGER_FRONT + 0.015, 0.0)
            fwd = max(float((tgt[:2] - T[:2, 3]) @ bias) + 0.01, 0.0)
            goal = chosen + np.array([d2[0], d2[1], 0.0]) * along + np.array([bias[0], bias[1], 0.0]) * fwd
            direction = (goal - chosen) / max(np.linalg.norm(goal - chosen), 1e-9)
        else:
            along_goal = float((tgt[:2] - chosen[:2]) @ d2) - H - self.FINGER_FRONT + 0.005
            goal = chosen + direction * max(along_goal / max(direction[:2] @ d2, 1e-6), 0.0)
        yaw = float(np.arctan2(direction[1], direction[0])) + np.pi / 2  # closing axis along the push
        self.clearance = best
        return chosen, direction, yaw, goal

    def _lane_clearance(self, obs, start: np.ndarray, direction: np.ndarray) -> float:
        """Smallest gap (m, negative when overlapping) between the closed fingers lowered at
        ``start`` and any other part, with a 1 cm margin."""
        perp = np.array([-direction[1], direction[0]])
        L, W = self.FINGERS_HALF_ALONG, self.FINGERS_HALF_ACROSS
        gap = np.inf
        for i, p in enumerate(obs["parts"]):
            if i == self.part:
                continue
            r = p[:2] - start[:2]
            leg_r = np.hypot(*self.spec.parts[i].half_extents[::2]) + 0.01
            gap = min(gap, max(abs(r @ direction[:2]) - L, abs(r @ perp) - W) - leg_r)
        return float(gap)

    def update(self, obs: dict) -> None:
        Ph = self.Phase
        ee = obs["robot"]["ee_pos"]
        st = P.scene_state_from_obs(obs)
        if self.phase is None:
            self._enter(Ph.RISE, [ee[0], ee[1], max(ee[2], self.cfg.safe_z)], R_DOWN, 1.0, noisy=True)
            return
        if self.phase == Ph.RISE and self._phase_over(obs):
            if P.stabilized(self.spec, st):
                self._enter(Ph.DONE, ee, self.goal.R, 1.0)
                self.finished = True
                return
            self._plan_next(obs)
        elif self.phase == Ph.ABOVE and self._phase_over(obs):
            self._enter(Ph.LOWER, self._start, self._R, 1.0, timeout=20)
        elif self.phase == Ph.LOWER and self._phase_over(obs):
            # Push just far enough to put the tabletop against the wall (+5 mm), not past it:
            # a hand driven far beyond the wall squeezes the soft contacts and the tabletop
            # springs back when released.
            goal = self._push_goal + (ee - self._start) * [1, 1, 0]
            self._enter(Ph.PUSH, goal, self._R, 1.0, timeout=45, threshold=0.0, speed=0.012)
        elif self.phase == Ph.PUSH:
            if self.k == 1:
                self._stall_ref = ee.copy()
            stalled = self.k >= 15 and np.linalg.norm(ee[:2] - self._stall_ref[:2]) < 0.01
            if self.k % 15 == 0:
                self._stall_ref = ee.copy()
            if self._push_done(obs) or self._timed_out() or stalled:
                self._enter(Ph.CLEAR, ee - self._dir * 0.01 + [0, 0, self.cfg.safe_z - ee[2]], self._R, 1.0, timeout=15)
        elif self.phase == Ph.CLEAR and self._phase_over(obs):
            if P.stabilized(self.spec, st):
                self._enter(Ph.DONE, ee, self.goal.R, 1.0)
                self.finished = True
                return
            self.push_index += 1
            if self.push_index >= len(self.PUSHES):
                self.push_index = 0
                self.rounds += 1
                if self.rounds > self.cfg.max_retries:
                    self.failed = self.finished = True
                    self._enter(Ph.DONE, ee, self.goal.R, 1.0)
                    return
            self._plan_next(obs)

    def _plan_next(self, obs) -> None:
        self._drag = False
        start, self._dir, yaw, self._push_goal = self._push_plan(obs)
        if self.clearance < 0.0 and self.push_index == 0:
            # No lane where the fingers come down clear of the legs: drag instead.
            self._drag = True
            start, self._dir, yaw, self._push_goal = self._push_plan(obs)
        self._R = rot_z(yaw) @ R_DOWN
        self._start = start
        self._enter(self.Phase.ABOVE, start + [0, 0, self.cfg.safe_z - start[2]], self._R, 1.0, timeout=40)

    def _push_done(self, obs) -> bool:
        T = self._top(obs)
        tgt = obs["stabilize_target"]
        yaw_ok = abs(float(wrap_angle(yaw_of(T[:3, :3]), np.pi / 2))) < np.deg2rad(2.0)
        d2 = self.PUSHES[self.push_index][0]
        if self._drag:
            return yaw_ok and np.linalg.norm(T[:2, 3] - tgt[:2]) < 0.004
        if self.push_index == 0:  # first push of a round: against its wall
            return yaw_ok and float(T[:2, 3] @ d2) >= float(tgt[:2] @ d2) - 0.002
        return yaw_ok and np.linalg.norm(T[:2, 3] - tgt[:2]) < 0.002


# ================================================================================== grasp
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

    FINGER_REACH = 0.055  # m from the leg axis to the outside of an open finger

    def _grasp_point(self, obs) -> np.ndarray:
        T = _pose(obs["parts"][self.part])
        return (T @ np.array([0.0, self.cfg.grasp_above, 0.0, 1.0]))[:3]

    def _grasp_yaw(self, obs) -> float:
        T = _pose(obs["parts"][self.part])
        ee_R = quat_to_mat(obs["robot"]["ee_quat"])
        yaw_now = yaw_of(ee_R @ R_DOWN.T)
        leg_yaw = yaw_of(T[:3, :3])
        best, best_score = None, -np.inf
        for k in range(4):
            yaw = leg_yaw + k * np.pi / 2
            u = np.array([-np.sin(yaw), np.cos(yaw)])  # finger closing axis, world xy
            clearance = np.inf
            for i, p in enumerate(obs["parts"]):
                if i == self.part:
                    continue
                for s in (-1.0, 1.0):
                    f = T[:2, 3] + s * self.FINGER_REACH * u
                    r = np.hypot(*self.spec.parts[i].half_extents[::2])
                    clearance = min(clearance, np.linalg.norm(f - p[:2]) - r)
            score = min(clearance, 0.05) - 0.01 * abs(float(wrap_angle(yaw - yaw_now)))
            if score > best_score:
                best, best_score = yaw, score
        return float(yaw_now + wrap_angle(best - yaw_now))

    def update(self, obs: dict) -> None:
        Ph = self.Phase
        ee = obs["robot"]["ee_pos"]
        if self.phase is None or self.phase == Ph.REOPEN and self._phase_over(obs):
            self._enter(Ph.RISE, [ee[0], ee[1], max(ee[2], self.cfg.safe_z)], quat_to_mat(obs["robot"]["ee_quat"]), -1.0, noisy=True)
            return
        if self.phase == Ph.RISE and self._phase_over(obs):
            self._yaw = self._grasp_yaw(obs)
            g = self._grasp_point(obs)
            self._enter(Ph.ABOVE, [g[0], g[1], self.cfg.safe_z], rot_z(self._yaw) @ R_DOWN, -1.0, timeout=40, noisy=True)
        elif self.phase == Ph.ABOVE and self._phase_over(obs):
            g = self._grasp_point(obs)
            self._enter(Ph.DESCEND, g, rot_z(self._yaw) @ R_DOWN, -1.0, timeout=25, threshold=0.004)
        elif self.phase == Ph.DESCEND and self._phase_over(obs):
            self._enter(Ph.CLOSE, ee, self.goal.R, 1.0, timeout=6, threshold=0.0)
        elif self.phase == Ph.CLOSE and self._timed_out():
            width = float(np.ravel(obs["robot"]["gripper_width"])[0])
            hw = 2 * self.spec.parts[self.part].half_extents[0]
            if width < hw - 0.008 or not np.all(obs["finger_contact"][self.part]):
                self._retry(obs)
                return
            self._enter(Ph.LIFT, [ee[0], ee[1], self.cfg.safe_z], self.goal.R, 1.0, timeout=25)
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
        self._enter(self.Phase.REOPEN, ee + [0, 0, 0.02], quat_to_mat(obs["robot"]["ee_quat"]), -1.0, timeout=5)


# ================================================================================= insert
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
        T_leg = _pose(obs["parts"][self.part])
        hole = _pose(obs["contacts"][self.contact])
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
        Ph = self.Phase
        ee = obs["robot"]["ee_pos"]
        leg, hole = self.part, self.contact
        engaged = int(obs["engaged"][hole]) == leg
        if self.phase is None:
            self._enter(Ph.RISE, [ee[0], ee[1], max(ee[2], self.cfg.safe_z)], quat_to_mat(obs["robot"]["ee_quat"]), 1.0, noisy=True)
            return
        if engaged and self.phase in (Ph.RISE, Ph.ABOVE, Ph.ALIGN, Ph.LOWER):
            self.action_noise = False
            self._enter(Ph.RELEASE, ee, self.goal.R, -1.0, timeout=4, threshold=0.0)
            return
        if self.phase == Ph.RISE and self._phase_over(obs):
            pos, R = self._tool_goal(obs, 0.05)
            self._enter(Ph.ABOVE, pos, R, 1.0, timeout=40, noisy=True)
        elif self.phase == Ph.ABOVE and self._phase_over(obs):
            self.action_noise = False  # the noisy transport is over; align precisely
            pos, R = self._tool_goal(obs, 0.008)
            self._enter(Ph.ALIGN, pos, R, 1.0, timeout=25, threshold=0.003)
        elif self.phase == Ph.ALIGN:
            if self.k % 5 == 0:  # re-measure the grip: the leg may have slipped in the fingers
                pos, R = self._tool_goal(obs, 0.008)
                self.goal.pos, self.goal.R = pos, R
            T_leg = _pose(obs["parts"][leg])
            h = _pose(obs["contacts"][hole])
            lateral = self._peg_end(T_leg) - h[:3, 3]
            lateral -= (lateral @ h[:3, 1]) * h[:3, 1]
            if np.linalg.norm(lateral) < 0.0012 or self._timed_out():
                pos, R = self._tool_goal(obs, -0.012)
                self._enter(Ph.LOWER, pos, R, 1.0, timeout=20, threshold=0.0, speed=0.004)
        elif self.phase == Ph.LOWER:
            if self._timed_out():
                self.retries += 1
                if self.retries > self.cfg.max_retries:
                    self.failed = self.finished = True
                    self._enter(Ph.DONE, ee, self.goal.R, 1.0)
                    return
                pos, R = self._tool_goal(obs, 0.015)
                self._enter(Ph.ALIGN, pos, R, 1.0, timeout=25, threshold=0.003)
        elif self.phase == Ph.RELEASE and self._timed_out():
            self._enter(Ph.BACK_OFF, ee + [0, 0, 0.04], self.goal.R, -1.0, timeout=10)
        elif self.phase == Ph.BACK_OFF and self._phase_over(obs):
            self._enter(Ph.DONE, ee, self.goal.R, -1.0)
            self.finished = True


# ================================================================================== screw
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

    Q7_LIMIT = 2.75  # rad, a margin inside the Panda's +-2.8973

    def _grasp_point(self, obs) -> np.ndarray:
        T = _pose(obs["parts"][self.part])
        return (T @ np.array([0.0, self.cfg.grasp_above, 0.0, 1.0]))[:3]

    def _screw_yaw(self, obs) -> float:
        """Grasp yaw whose turn keeps wrist joint 7 inside its range (yaw = const - q7)."""
        T = _pose(obs["parts"][self.part])
        yaw_now = yaw_of(quat_to_mat(obs["robot"]["ee_quat"]) @ R_DOWN.T)
        q7 = float(obs["robot"]["joint_pos"][-1])
        leg_yaw = yaw_of(T[:3, :3])
        options = []
        for k in range(-4, 5):
            yaw = yaw_now + wrap_angle(leg_yaw - yaw_now, np.pi / 2) + k * np.pi / 2
            q7_at = q7 - (yaw - yaw_now)
            q7_after = q7_at - self.cfg.screw_turn
            if abs(q7_at) < self.Q7_LIMIT and abs(q7_after) < self.Q7_LIMIT:
                options.append((abs(yaw - yaw_now), yaw))
        return float(min(options)[1]) if options else float(yaw_now + wrap_angle(leg_yaw - yaw_now, np.pi / 2))

    def _assembled(self, obs) -> bool:
        return P.screwed(self.spec, P.scene_state_from_obs(obs), self.part, self.contact)

    def update(self, obs: dict) -> None:
        Ph = self.Phase
        ee = obs["robot"]["ee_pos"]
        R_now = quat_to_mat(obs["robot"]["ee_quat"])
        if self.phase is None:
            self._yaw = self._screw_yaw(obs)
            g = self._grasp_point(obs)
            self._enter(Ph.APPROACH, g + [0, 0, 0.03], rot_z(self._yaw) @ R_DOWN, -1.0, timeout=30)
            return
        if self.phase in (Ph.OPEN, Ph.RAISE, Ph.APPROACH) and self._assembled(obs):
            self._enter(Ph.BACK_OFF, ee + [0, 0, 0.05], R_now, -1.0, timeout=10)
            return
        if self.phase == Ph.APPROACH and self._phase_over(obs):
            self._enter(Ph.DESCEND, self._grasp_point(obs), self.goal.R, -1.0, timeout=15, threshold=0.004)
        elif self.phase == Ph.DESCEND and self._phase_over(obs):
            self._enter(Ph.CLOSE, self._grasp_point(obs), self.goal.R, 1.0, timeout=4, threshold=0.0)
        elif self.phase == Ph.CLOSE and self._timed_out():
            if int(obs["engaged"][self.contact]) != self.part:
                self.failed = self.finished = True
                self._enter(Ph.DONE, ee, R_now, -1.0)
                return
            g = self._grasp_point(obs)
            self._enter(Ph.TURN, g - [0, 0, self.cfg.screw_press], rot_z(self._yaw + self.cfg.screw_turn) @ R_DOWN,
                        1.0, timeout=14)
        elif self.phase == Ph.TURN and self._phase_over(obs):
            self._enter(Ph.OPEN, ee, R_now, -1.0, timeout=3, threshold=0.0)
        elif self.phase == Ph.OPEN and self._timed_out():
            self._enter(Ph.RAISE, ee + [0, 0, 0.012], R_now, -1.0, timeout=4, threshold=0.002)
        elif self.phase == Ph.RAISE and self._phase_over(obs):
            self.retries += 1
            if self.retries > 16:
                self.failed = self.finished = True
                self._enter(Ph.DONE, ee, R_now, -1.0)
                return
            self._yaw = self._screw_yaw(obs)
            g = self._grasp_point(obs)
            self._enter(Ph.APPROACH, g + [0, 0, 0.012], rot_z(self._yaw) @ R_DOWN, -1.0, timeout=12)
        elif self.phase == Ph.BACK_OFF and self._phase_over(obs):
            self._enter(Ph.DONE, ee, R_now, -1.0)
            self.finished = True
