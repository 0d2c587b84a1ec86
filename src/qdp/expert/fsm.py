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

EXPERT_VERSION = 2
"""Bumped when the expert's behaviour changes; recorded in every demonstration store. 2: grasp
yaw from the fingers' swept footprint, screw until seated (1: stores before versions were kept)."""
R_DOWN = np.diag([1.0, -1.0, -1.0])  # tool z down; fingers close along the tool's y axis
PAD_BELOW_TCP = 0.050  # m, lowest point of the Panda's finger pads below the tool centre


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
        from qdp.assembly.transforms import rot6d_action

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
    def _grasp_point(self, obs) -> np.ndarray:
        """World position of the part's grasp point: its frame origin + ``grasp_above`` along
        its axis (the middle of a leg's body)."""
        T = _pose(obs["parts"][self.part])
        return (T @ np.array([0.0, self.cfg.grasp_above, 0.0, 1.0]))[:3]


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
    """Push the tabletop into the fixture corner by pressing on it from above: the closed
    fingertips come down on its face near the centre and press (about 10 N), the wrist turns
    to square it with the walls, then the hand drags it into the corner, where the walls stop
    it. The hand stays above the tabletop the whole time, so standing legs are never touched.
    """

    class Phase(Enum):
        RISE = auto()
        ABOVE = auto()
        PRESS = auto()
        TURN = auto()
        DRAG = auto()
        SETTLE = auto()
        LIFT = auto()
        DONE = auto()

    PRESS_DEPTH = 0.012  # m, goal below the tabletop's face: the OSC's stiffness makes ~10 N
    OVERSHOOT = 0.006  # m, drag goal past the corner pose, along each wall's normal

    def _top(self, obs) -> np.ndarray:
        return _pose(obs["parts"][self.part])

    def _press_z(self, obs) -> float:
        T = self._top(obs)
        face = T[2, 3] + self.spec.parts[self.part].half_extents[1]
        return face - self.PRESS_DEPTH + PAD_BELOW_TCP

    def update(self, obs: dict) -> None:
        Ph = self.Phase
        ee = obs["robot"]["ee_pos"]
        R_now = quat_to_mat(obs["robot"]["ee_quat"])
        T = self._top(obs)
        tgt = obs["stabilize_target"]
        if self.phase is None:
            self._enter(Ph.RISE, [ee[0], ee[1], max(ee[2], self.cfg.safe_z)], R_now, 1.0, noisy=True)
            return
        if self.phase == Ph.RISE and self._phase_over(obs):
            if P.stabilized(self.spec, P.scene_state_from_obs(obs)):
                self._finish(obs)
                return
            # Press point: the tabletop's centre (solid; the holes are near the corners).
            self._psi = float(wrap_angle(yaw_of(T[:3, :3]), np.pi / 2))
            yaw = yaw_of(R_now @ R_DOWN.T)
            self._yaw0 = float(yaw + wrap_angle(0.0 - yaw, np.pi / 2))  # any square tool yaw
            self._R0 = rot_z(self._yaw0) @ R_DOWN
            self._enter(Ph.ABOVE, [T[0, 3], T[1, 3], self.cfg.safe_z], self._R0, 1.0, timeout=40, noisy=True)
        elif self.phase == Ph.ABOVE and self._phase_over(obs):
            self._enter(Ph.PRESS, [T[0, 3], T[1, 3], self._press_z(obs)], self._R0, 1.0, timeout=20,
                        threshold=self.PRESS_DEPTH + 0.004)
        elif self.phase == Ph.PRESS and self._phase_over(obs):
            # Turn the wrist by the tabletop's yaw error: the pressed fingertips turn it.
            self._enter(Ph.TURN, [T[0, 3], T[1, 3], self._press_z(obs)], rot_z(self._yaw0 - self._psi) @ R_DOWN, 1.0,
                        timeout=15, threshold=self.PRESS_DEPTH + 0.004)
        elif self.phase == Ph.TURN and self._phase_over(obs):
            # Drag: move the pressed point by the offset that brings the tabletop's centre to
            # the corner pose, plus a little overshoot into both walls.
            d = tgt[:2] - T[:2, 3] + self.OVERSHOOT
            goal = np.array([ee[0] + d[0], ee[1] + d[1], self._press_z(obs)])
            self._enter(Ph.DRAG, goal, R_now, 1.0, timeout=40, threshold=0.0, speed=0.01)
        elif self.phase == Ph.DRAG:
            done = np.linalg.norm(T[:2, 3] - tgt[:2]) < 0.003
            if done or self._timed_out() or (self.k > 5 and np.linalg.norm(ee[:2] - self.goal.pos[:2]) < 0.002):
                self._enter(Ph.SETTLE, ee, R_now, 1.0, timeout=3, threshold=0.0)
        elif self.phase == Ph.SETTLE and self._timed_out():
            self._enter(Ph.LIFT, [ee[0], ee[1], self.cfg.safe_z], R_now, 1.0, timeout=15)
        elif self.phase == Ph.LIFT and self._phase_over(obs):
            if P.stabilized(self.spec, P.scene_state_from_obs(obs)):
                self._finish(obs)
                return
            self.retries += 1
            if self.retries > self.cfg.max_retries:
                self.failed = self.finished = True
                self._enter(Ph.DONE, ee, R_now, 1.0)
                return
            self.phase = Ph.RISE  # plan another press-turn-drag from where it is now
            self.k = self.goal.timeout

    def _finish(self, obs) -> None:
        self._enter(self.Phase.DONE, obs["robot"]["ee_pos"], quat_to_mat(obs["robot"]["ee_quat"]), 1.0)
        self.finished = True


# ================================================================================== grasp
# Footprint swept by each finger as it closes (m), measured on the Panda's finger collision
# geometry: from the open finger's outer face (66 mm from the tool centre along the closing
# direction) in to where its pads meet the part, and 20 mm either side across.
FINGER_OUTER, FINGER_HALF_ACROSS = 0.066, 0.020
# Tool yaws tried around each face-aligned one: a square leg closed on up to 30 degrees off its
# faces turns into the pads (it stands on a low-friction table), so a crowded leg can still be
# taken between its neighbours instead of knocking one over.
YAW_OFFSETS = np.deg2rad(np.arange(-30.0, 31.0, 5.0))
CLEARANCE_WANTED = 0.004  # m of room between the closing fingers and any other part


def part_footprints(spec: FurnitureSpec, parts: np.ndarray, skip: set[int], above_z: float) -> list[np.ndarray]:
    """``(K, 2)`` xy points covering the footprint of every part not in ``skip`` that reaches
    above height ``above_z`` (its bounding box's faces, sampled and projected).

    Args:
        parts: ``(P, 7)`` part poses (position, quaternion wxyz), m.
    """
    g = np.linspace(-1.0, 1.0, 5)
    a, b = (x.ravel() for x in np.meshgrid(g, g))
    out = []
    for i, row in enumerate(parts):
        if i in skip:
            continue
        p = spec.parts[i]
        h, c = np.asarray(p.half_extents), np.asarray(p.bbox_center)
        faces = []
        for ax in range(3):
            o1, o2 = [k for k in range(3) if k != ax]
            for sgn in (-1.0, 1.0):
                pts = np.zeros((a.size, 3))
                pts[:, ax] = sgn * h[ax]
                pts[:, o1], pts[:, o2] = a * h[o1], b * h[o2]
                faces.append(pts + c)
        T = _pose(row)
        world = np.concatenate(faces) @ T[:3, :3].T + T[:3, 3]
        if world[:, 2].max() > above_z:
            out.append(world[:, :2])
    return out


def finger_room(footprints: list[np.ndarray], centre: np.ndarray, yaw: float, inner: float) -> float:
    """Smallest gap (m, negative when overlapping) between the area the two fingers sweep as
    they close on a part of half-width ``inner`` at ``centre`` (xy) with tool yaw ``yaw``, and
    the ``footprints``."""
    u = np.array([-np.sin(yaw), np.cos(yaw)])  # closing axis
    v = np.array([np.cos(yaw), np.sin(yaw)])
    half = np.array([(FINGER_OUTER - inner) / 2, FINGER_HALF_ACROSS])
    mid = (FINGER_OUTER + inner) / 2
    gap = np.inf
    for pts in footprints:
        for sgn in (-1.0, 1.0):
            rel = pts - (centre[:2] + sgn * mid * u)
            local = np.abs(np.stack([rel @ u, rel @ v], axis=1)) - half
            outside = np.linalg.norm(np.maximum(local, 0.0), axis=1)
            inside = np.minimum(local.max(axis=1), 0.0)  # depth of points inside the sweep
            gap = min(gap, float(np.min(outside + inside)))
    return gap


def grasp_options(spec: FurnitureSpec, parts: np.ndarray, part: int,
                  skip: set[int] | None = None) -> list[tuple[float, float, float]]:
    """Every candidate top-down grasp of leg ``part``: ``(room m, offset rad, tool yaw rad)``
    for the four face-aligned yaws and :data:`YAW_OFFSETS` around each; parts in ``skip``
    (besides ``part`` itself) are treated as absent."""
    T = _pose(parts[part])
    grasp_z = (T @ np.array([0.0, ExpertConfig.grasp_above, 0.0, 1.0]))[2]
    footprints = part_footprints(spec, parts, {part} | (skip or set()), grasp_z - PAD_BELOW_TCP)
    inner = spec.parts[part].half_extents[0]
    leg_yaw = yaw_of(T[:3, :3])
    return [(finger_room(footprints, T[:3, 3], leg_yaw + k * np.pi / 2 + off, inner), float(off),
             float(leg_yaw + k * np.pi / 2 + off))
            for k in range(4) for off in YAW_OFFSETS]


def grasp_room(spec: FurnitureSpec, parts: np.ndarray, part: int, skip: set[int] | None = None) -> float:
    """The most room (m) any candidate grasp of ``part`` leaves (:func:`grasp_options`)."""
    return max(o[0] for o in grasp_options(spec, parts, part, skip))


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
        options = grasp_options(self.spec, obs["parts"], self.part)
        ok = [o for o in options if o[0] >= CLEARANCE_WANTED]
        if ok:
            yaw = min(ok, key=lambda o: (round(abs(o[1]), 6), abs(float(wrap_angle(o[2] - yaw_now)))))[2]
        else:
            yaw = max(options, key=lambda o: o[0])[2]
        return float(yaw_now + wrap_angle(yaw - yaw_now))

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
    PAD_CLEARANCE = 0.006  # m, pads kept above the tabletop's face (else the turn drags it)

    def _screw_point(self, obs) -> np.ndarray:
        """The grasp point, raised where needed so the pads stay clear of the tabletop as the
        leg sinks."""
        g = self._grasp_point(obs)
        top = _pose(obs["parts"][self.spec.part_id(self.spec.base)])
        face = top[2, 3] + self.spec.parts[self.spec.part_id(self.spec.base)].half_extents[1]
        g[2] = max(g[2], face + PAD_BELOW_TCP + self.PAD_CLEARANCE)
        return g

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

    SEATED_COS = float(np.cos(np.deg2rad(8.0)))

    def _assembled(self, obs) -> bool:
        """Screwed *tight*: inside the assembly tolerance and turned to within 8 degrees of
        the seated orientation. The tolerance alone (20 degrees) is met a quarter turn before
        the leg seats; a leg left there drifts out of it while later legs are screwed."""
        st = P.scene_state_from_obs(obs)
        if not P.screwed(self.spec, st, self.part, self.contact):
            return False
        return P.seated_alignment(self.spec, st, self.part, self.contact) >= self.SEATED_COS

    def update(self, obs: dict) -> None:
        Ph = self.Phase
        ee = obs["robot"]["ee_pos"]
        R_now = quat_to_mat(obs["robot"]["ee_quat"])
        if self.phase is None:
            self._yaw = self._screw_yaw(obs)
            g = self._screw_point(obs)
            self._enter(Ph.APPROACH, g + [0, 0, 0.03], rot_z(self._yaw) @ R_DOWN, -1.0, timeout=30)
            return
        if self.phase in (Ph.OPEN, Ph.RAISE, Ph.APPROACH) and self._assembled(obs):
            self._enter(Ph.BACK_OFF, ee + [0, 0, 0.05], R_now, -1.0, timeout=10)
            return
        if self.phase == Ph.APPROACH and self._phase_over(obs):
            self._enter(Ph.DESCEND, self._screw_point(obs), self.goal.R, -1.0, timeout=15, threshold=0.004)
        elif self.phase == Ph.DESCEND and self._phase_over(obs):
            self._enter(Ph.CLOSE, self._screw_point(obs), self.goal.R, 1.0, timeout=4, threshold=0.0)
        elif self.phase == Ph.CLOSE and self._timed_out():
            if int(obs["engaged"][self.contact]) != self.part:
                self.failed = self.finished = True
                self._enter(Ph.DONE, ee, R_now, -1.0)
                return
            g = self._screw_point(obs)
            press = min(self.cfg.screw_press, max(self._grasp_point(obs)[2] - g[2] + self.cfg.screw_press, 0.002))
            self._enter(Ph.TURN, g - [0, 0, press], rot_z(self._yaw + self.cfg.screw_turn) @ R_DOWN,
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
            g = self._screw_point(obs)
            self._enter(Ph.APPROACH, g + [0, 0, 0.012], rot_z(self._yaw) @ R_DOWN, -1.0, timeout=12)
        elif self.phase == Ph.BACK_OFF and self._phase_over(obs):
            self._enter(Ph.DONE, ee, R_now, -1.0)
            self.finished = True
