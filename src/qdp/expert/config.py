"""Tuning of the scripted expert: every number its skill machines use, named, in one place.

``ExpertConfig`` holds what all skills share (safe height, speeds, thresholds, noise) and one
frozen dataclass per skill for the numbers of its phases (goal heights, time-outs in control
steps of 0.1 s, thresholds in metres). Changing any default changes the demonstrations: bump
:data:`EXPERT_VERSION` with it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from qdp.sim.robots import RobotSpec

EXPERT_VERSION = 4
"""Bumped when the expert's behaviour changes; recorded in every demonstration store. 4: the
stabilize drag goes round the legs standing in its way (an L-shaped route along the walls'
normals) instead of straight through them, and the Kinova's numbers come from its spec. 3: the
screw's wrist turn to a grasp yaw more than ``ScrewTuning.max_direct_turn`` away goes in two
halves, the way the joint-limit check chose. 2: grasp yaw from the fingers' swept footprint,
screw until seated (1: stores before versions were kept)."""


@dataclass(frozen=True)
class StabilizeTuning:
    """Pressing the tabletop into the fixture corner (:class:`~qdp.expert.stabilize.Stabilize`)."""

    above_timeout: int = 40
    press_depth: float = 0.012  # m, goal below the tabletop's face: the OSC's stiffness makes ~10 N
    press_timeout: int = 20
    press_slack: float = 0.004  # m, added to press_depth for the press / turn thresholds
    turn_timeout: int = 15
    overshoot: float = 0.006  # m, drag goal past the corner pose, along each wall's normal
    drag_timeout: int = 40
    drag_speed: float = 0.01  # m per step
    at_corner: float = 0.003  # m, tabletop centre from the corner pose that ends the drag
    stall_after: int = 5  # steps of drag before a stalled hand ends it
    stall_distance: float = 0.002  # m, hand this close to its drag goal: stalled
    settle_steps: int = 3
    lift_timeout: int = 15
    route_clearance: float = 0.01  # m kept between the dragged tabletop and the legs standing about


@dataclass(frozen=True)
class GraspTuning:
    """Picking a leg from above (:class:`~qdp.expert.grasp.Grasp`)."""

    above_timeout: int = 40
    descend_timeout: int = 25
    descend_threshold: float = 0.004
    close_steps: int = 6
    width_slack: float = 0.008  # m, closed narrower than the leg by more than this: missed
    lift_timeout: int = 25
    reopen_rise: float = 0.02  # m, tool raised while re-opening for another try
    reopen_timeout: int = 5


@dataclass(frozen=True)
class InsertTuning:
    """Lowering the grasped leg's peg into a hole (:class:`~qdp.expert.insert.Insert`).

    Heights are of the peg end above the hole face (m)."""

    above_height: float = 0.05
    above_timeout: int = 40
    align_height: float = 0.008
    align_timeout: int = 25
    align_threshold: float = 0.003
    regrip_every: int = 5  # steps between re-measurements of the grip while aligning
    aligned_lateral: float = 0.0012  # m, peg end off the hole axis that ends the alignment
    lower_height: float = -0.012
    lower_timeout: int = 20
    lower_speed: float = 0.004  # m per step
    retry_height: float = 0.015
    release_steps: int = 4
    back_off: float = 0.04  # m, tool raised after releasing
    back_off_timeout: int = 10


@dataclass(frozen=True)
class ScrewTuning:
    """Turning the engaged leg until seated (:class:`~qdp.expert.screw.Screw`)."""

    approach_above: float = 0.03  # m, above the screw point on the first approach
    approach_timeout: int = 30
    descend_timeout: int = 15
    descend_threshold: float = 0.004
    close_steps: int = 4
    min_press: float = 0.002  # m, least downward push while turning
    turn_timeout: int = 14
    open_steps: int = 3
    raise_height: float = 0.012
    raise_timeout: int = 4
    raise_threshold: float = 0.002
    max_cycles: int = 16
    reapproach_above: float = 0.012
    reapproach_timeout: int = 12
    back_off: float = 0.05
    back_off_timeout: int = 10
    q7_limit: float = 2.75  # rad, inside the wrist joint's range (ExpertPolicy: the robot's range - wrist_margin)
    wrist_margin: float = 0.1473  # rad, kept from the wrist joint's limit (the Panda's 2.8973 -> 2.75)
    pad_clearance: float = 0.006  # m, pads kept above the tabletop's face (else the turn drags it)
    seated_deg: float = 8.0  # screwed tight: within this of the seated orientation
    max_direct_turn: float = float(np.deg2rad(150.0))  # rad, larger wrist turns to the grasp yaw go in two halves

    @property
    def seated_cos(self) -> float:
        return float(np.cos(np.deg2rad(self.seated_deg)))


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
        pad_below_tcp: the robot's finger pads reach this far below the tool centre, m (from
            its :class:`~qdp.sim.robots.RobotSpec`; :class:`~qdp.expert.policy.ExpertPolicy`
            sets it, ``finger_sweep`` -- the open fingers' outer reach along the closing
            direction and half width across it, m -- and ``screw.q7_limit`` from the robot it is
            given).
        stabilize / grasp / insert / screw: each skill's own numbers.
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
    pad_below_tcp: float = 0.050
    finger_sweep: tuple[float, float] = (0.066, 0.020)
    stabilize: StabilizeTuning = field(default_factory=StabilizeTuning)
    grasp: GraspTuning = field(default_factory=GraspTuning)
    insert: InsertTuning = field(default_factory=InsertTuning)
    screw: ScrewTuning = field(default_factory=ScrewTuning)


def for_robot(config: ExpertConfig, robot: RobotSpec) -> ExpertConfig:
    """``config`` with the numbers that belong to the robot taken from its spec: how far its pads
    reach below the tool centre, and the wrist range the screw keeps inside (``q7_limit``: the
    last joint's range less ``wrist_margin``; unlimited for a wrist that turns without limit)."""
    limit = float("inf") if robot.wrist_limit is None else robot.wrist_limit - config.screw.wrist_margin
    return replace(config, pad_below_tcp=robot.pad_below_tcp, finger_sweep=robot.finger_sweep,
                   screw=replace(config.screw, q7_limit=limit))
