"""The skill machines' common base: goals, bounded-speed commands, time-outs and noise.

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
from enum import Enum

import numpy as np

from qdp.assembly.furniture import FurnitureSpec
from qdp.assembly.transforms import axis_angle_to_quat, make_pose, quat_to_mat, rot6d_action, rot_z, wrap_angle, yaw_of
from qdp.expert.config import ExpertConfig

R_DOWN = np.diag([1.0, -1.0, -1.0])  # tool z down; fingers close along the tool's y axis


@dataclass
class _Goal:
    pos: np.ndarray
    R: np.ndarray
    grip: float
    timeout: int
    threshold: float
    speed: float


def pose_of(row: np.ndarray) -> np.ndarray:
    """``(4, 4)`` pose of a ``(7,)`` observation row (position, quaternion wxyz)."""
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
        T = pose_of(obs["parts"][self.part])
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
    return quat_to_mat(axis_angle_to_quat(axis, max_angle)) @ R
