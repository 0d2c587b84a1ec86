"""The assembly simulator: model, robot control at the policy rate, threads, state I/O.

:class:`AssemblySim` knows nothing of gymnasium; :mod:`qdp.sim.env` wraps it. One control
step (``1 / control_hz`` s) runs ``substeps`` physics steps, recomputing the OSC torque every
``osc_every`` of them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import mujoco
import numpy as np

from qdp.assembly.furniture import FurnitureSpec, get_furniture
from qdp.assembly.predicates import SceneState, _symmetric_rotations
from qdp.assembly.transforms import make_pose, mat_to_quat, pose_inv, rot_x, rot_z
from qdp.sim.controller import OSCGains, OperationalSpaceController
from qdp.sim.robots import RobotSpec, get_robot
from qdp.assembly.cell import FixtureSpec
from qdp.sim.scene import CalibrationBoard, build_scene_xml
from qdp.sim.thread import Threads, _body_pose


class SimulationUnstable(RuntimeError):
    """The physics diverged (non-finite state or MuJoCo's bad-acceleration warning)."""


@dataclass(frozen=True)
class SimConfig:
    """Simulator settings.

    Attributes:
        furniture: ``"square_table"`` or ``"one_leg"``.
        robot: robot registry name.
        timestep: physics step, s.
        control_hz: policy rate, Hz.
        osc_every: physics steps between OSC recomputations.
        gains: OSC gains.
        shape_variants: ``{leg name: variant}`` (:mod:`qdp.sim.shapes`).
        calibration_board: a ChArUco board rendered on the hand for ``qdp calibrate``
            (:class:`qdp.sim.scene.CalibrationBoard`); None (the default): no board.
    """

    furniture: str = "square_table"
    robot: str = "panda"
    timestep: float = 0.002
    control_hz: float = 10.0
    osc_every: int = 10
    gains: OSCGains = OSCGains()
    shape_variants: dict[str, str] = field(default_factory=dict)
    calibration_board: CalibrationBoard | None = None

    @property
    def substeps(self) -> int:
        return int(round(1.0 / (self.control_hz * self.timestep)))


# Poses of parts resting on the table (world frame): a FurnitureBench part frame has its
# y axis up when the tabletop lies face-up and a leg stands peg-down.
UPRIGHT = rot_x(np.pi / 2)


def resting_pose(spec: FurnitureSpec, part: int, x: float, y: float, yaw: float) -> np.ndarray:
    """``(4, 4)`` world pose of ``part`` resting upright on the table at ``(x, y)``, yaw ``yaw``."""
    p = spec.parts[part]
    z = p.half_extents[1] - p.bbox_center[1]
    return make_pose([x, y, z], rot_z(yaw) @ UPRIGHT)


def _compile_quietly(xml: str) -> mujoco.MjModel:
    # MuJoCo's OBJ decoder warns on stderr about FurnitureBench's texture coordinates (which
    # qdp does not use); silence the C-level stderr for the compile only.
    fd = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        return mujoco.MjModel.from_xml_string(xml)
    finally:
        os.dup2(fd, 2)
        os.close(fd)
        os.close(devnull)


class AssemblySim:
    """One MuJoCo scene of a furniture and a robot.

    Attributes:
        spec: the furniture; ``robot``: the arm; ``model``/``data``: MuJoCo.
    """

    def __init__(self, config: SimConfig = SimConfig()):
        self.config = config
        self.spec: FurnitureSpec = get_furniture(config.furniture)
        self.robot: RobotSpec = get_robot(config.robot)
        self.fixture = FixtureSpec()
        self.xml = build_scene_xml(
            self.spec, self.robot, timestep=config.timestep, fixture=self.fixture,
            shape_variants=config.shape_variants, calibration_board=config.calibration_board,
        )
        self.model = _compile_quietly(self.xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.part_bodies = np.array([m.body(p.name).id for p in self.spec.parts])
        self.part_qpos = np.array([m.joint(f"{p.name}_free").qposadr[0] for p in self.spec.parts])
        self.part_dofs = np.array([m.joint(f"{p.name}_free").dofadr[0] for p in self.spec.parts])
        self.arm_joint_ids = np.array([m.joint(j).id for j in self.robot.arm_joints])
        self.arm_qpos = m.jnt_qposadr[self.arm_joint_ids]
        self.arm_dofs = m.jnt_dofadr[self.arm_joint_ids]
        self.finger_qpos = np.array([m.joint(j).qposadr[0] for j in self.robot.finger_joints])
        self.finger_dofs = np.array([m.joint(j).dofadr[0] for j in self.robot.finger_joints])
        # every joint of the gripper (the two slides, or a linkage's joints) and its open pose
        self.gripper_qpos = np.array([m.joint(j).qposadr[0] for j in self.robot.linkage_joints])
        self.gripper_dofs = np.array([m.joint(j).dofadr[0] for j in self.robot.linkage_joints])
        tree = np.concatenate([self.arm_dofs, self.gripper_dofs])
        self.tree_dofs = np.sort(tree)
        self.tcp_site = m.site(self.robot.tcp_site).id
        self.hole_sites = np.array([m.site(c.name).id for c in self.spec.contacts])
        self.arm_act = np.array([m.actuator(f"{j}_motor").id for j in self.robot.arm_joints])
        self.finger_act = np.array([m.actuator(a).id for a in (
            self.robot.gripper_actuators or tuple(f"{j}_servo" for j in self.robot.finger_joints))])
        self._grip_ctrl = self.robot.gripper_ctrl or (self.robot.max_width / 2, 0.0)
        self.osc = OperationalSpaceController(
            m, self.data, self.arm_dofs, self.tree_dofs, self.tcp_site,
            self.robot.torque_limits, self.robot.null_qpos, config.gains,
        )
        self.threads = Threads(m, self.spec, self.part_bodies)
        # angular dofs of every part and nut hinge: watched for spin while a thread is engaged
        self._spin_dofs = np.concatenate(
            [np.arange(a + 3, a + 6) for a in self.part_dofs] + [self.threads.turn_dofs]
        )
        self.finger_bodies = np.array(
            [m.body(n).id for n in self.robot.finger_bodies]
        )
        self.part_geoms = [
            set(np.flatnonzero(m.geom_bodyid == b).tolist()) for b in self.part_bodies
        ]
        self._geom_part = -np.ones(m.ngeom, dtype=np.int64)
        for i, b in enumerate(self.part_bodies):
            self._geom_part[m.geom_bodyid == b] = i
        fx, fy = self.fixture.corner
        top = self.spec.parts[self.spec.part_id(self.spec.base)]
        self.stabilize_target = resting_pose(
            self.spec, self.spec.part_id(self.spec.base),
            fx - top.half_extents[0], fy - top.half_extents[2], 0.0,
        )
        self.target_pos = np.zeros(3)
        self.target_mat = np.eye(3)
        self.grip_closed = False
        self.unstable = False
        self.released: list[tuple[int, int]] = []
        self._sym_stack: dict[int, np.ndarray] = {}

    # ------------------------------------------------------------------ reset
    def reset(self, part_poses: np.ndarray, assembled: dict[int, int] | None = None,
              arm_qpos: np.ndarray | None = None) -> None:
        """Place parts at ``part_poses`` ``(P, 4, 4)``, the arm at home, gripper open.

        ``assembled`` ``{part id: contact id}`` seats those legs, engaged, in those holes
        (their entries in ``part_poses`` are ignored).
        """
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.threads.clear(d)
        d.qpos[self.arm_qpos] = self.robot.home_qpos if arm_qpos is None else arm_qpos
        if self.robot.width_table is None:
            d.qpos[self.finger_qpos] = self.robot.max_width / 2
        else:  # a linkage opens at its driver's zero, every coupled joint with it
            d.qpos[self.gripper_qpos] = 0.0
        for i, T in enumerate(part_poses):
            self._set_part_pose(i, T)
        mujoco.mj_kinematics(m, d)
        for i, j in (assembled or {}).items():
            self.seat(i, j)
        mujoco.mj_forward(m, d)
        self.target_pos = d.site_xpos[self.tcp_site].copy()
        self.target_mat = d.site_xmat[self.tcp_site].reshape(3, 3).copy()
        self.grip_closed = False
        self._apply_gripper()
        self._clear_warnings()
        self.unstable = False
        self.released = []

    def seat(self, part: int, contact: int) -> None:
        """Put ``part`` seated and engaged in ``contact`` (for pre-assembled starts)."""
        d = self.data
        base = self.spec.part_id(self.spec.base)
        Tb = _body_pose(d, self.part_bodies[base])
        T = Tb @ self.spec.assembled_rel_pose(self.spec.parts[part].name, self.spec.contacts[contact].name)
        self._set_part_pose(part, T)
        h = self.threads.holes[contact]
        d.qpos[h.slide_qpos] = 0.0
        d.qpos[h.turn_qpos] = 0.0
        mujoco.mj_kinematics(self.model, d)
        Tn = _body_pose(d, h.nut_body)

        rel = pose_inv(Tn) @ T
        table = self.threads.as_array().reshape(-1, 8)
        table[contact, 0] = part
        table[contact, 1:4] = rel[:3, 3]
        table[contact, 4:] = mat_to_quat(rel[:3, :3])
        self.threads.load_array(d, table.ravel())

    def move_part(self, i: int, T_new: np.ndarray) -> None:
        """Teleport part ``i`` to the world pose ``T_new`` (velocities kept); legs engaged in
        it are carried along rigidly so their threads stay consistent."""
        T_old = _body_pose(self.data, self.part_bodies[i])
        delta = T_new @ np.linalg.inv(T_old)
        a = self.part_qpos[i]
        self.data.qpos[a:a + 3] = T_new[:3, 3]
        self.data.qpos[a + 3:a + 7] = mat_to_quat(T_new[:3, :3])
        if i == self.spec.part_id(self.spec.base):
            for leg in self.threads.engaged:
                if leg >= 0:
                    Tl = delta @ _body_pose(self.data, self.part_bodies[leg])
                    b = self.part_qpos[leg]
                    self.data.qpos[b:b + 3] = Tl[:3, 3]
                    self.data.qpos[b + 3:b + 7] = mat_to_quat(Tl[:3, :3])
        mujoco.mj_kinematics(self.model, self.data)

    def _set_part_pose(self, i: int, T: np.ndarray) -> None:
        a = self.part_qpos[i]
        self.data.qpos[a:a + 3] = T[:3, 3]
        self.data.qpos[a + 3:a + 7] = mat_to_quat(T[:3, :3])
        self.data.qvel[self.part_dofs[i]:self.part_dofs[i] + 6] = 0.0

    # ---------------------------------------------------------------- control
    def set_target(self, pos: np.ndarray, mat: np.ndarray, grip_closed: bool) -> None:
        """Target tool-centre pose (world, m) and gripper state for the next control step."""
        self.target_pos = np.asarray(pos, dtype=np.float64)
        self.target_mat = np.asarray(mat, dtype=np.float64)
        self.grip_closed = bool(grip_closed)

    def _apply_gripper(self) -> None:
        self.data.ctrl[self.finger_act] = self._grip_ctrl[1] if self.grip_closed else self._grip_ctrl[0]

    def control_step(self) -> list[tuple[int, int]]:
        """Advance one control period. Returns new thread engagements (disengagements of
        legs turned out are in :attr:`released`).

        While a thread slides the physics runs one step at a time, its flank friction set
        from each step's solved load (:meth:`Threads.after_step`); while every engaged thread
        is stuck, a chunk of ``osc_every`` steps at a time with the slip check at its end.

        Raises :class:`SimulationUnstable` if the physics diverges.
        """
        m, d = self.model, self.data
        cfg = self.config
        self._apply_gripper()
        self.osc.set_target(self.target_pos, self.target_mat)
        new = []
        self.released = []
        threads = self.threads
        warnings_before = self._warnings()
        for _ in range(cfg.substeps // cfg.osc_every):
            d.ctrl[self.arm_act] = self.osc.torque()
            if threads.n_engaged:
                spin = float(np.abs(d.qvel[self._spin_dofs]).max()) * cfg.timestep
                if spin < self.MAX_TURN_PER_STEP and threads.all_stuck(d):
                    # Every thread stuck: run the chunk in C and check for slip at its end (a
                    # thread starts to slip at most osc_every steps late, never creeps).
                    mujoco.mj_step(m, d, cfg.osc_every)
                    threads.after_step(d)
                else:
                    self._step_threads_sliding(m, d, spin)
            else:
                mujoco.mj_step(m, d, cfg.osc_every)
            new += threads.update(d)
        self._check_stable(warnings_before)
        self._sync_observables()
        return new

    def _step_threads_sliding(self, m, d, spin: float) -> None:
        """``osc_every`` physics steps one at a time, each followed by the threads' stick/slip
        update. A tumbling assembly (a weld between two free bodies) cannot be followed at
        more than ~0.05 rad a step: such steps are split (up to 16)."""
        cfg, threads = self.config, self.threads
        for k in range(cfg.osc_every):
            if k:
                spin = float(np.abs(d.qvel[self._spin_dofs]).max()) * cfg.timestep
            n = 1 if spin < self.MAX_TURN_PER_STEP else min(int(np.ceil(spin / self.MAX_TURN_PER_STEP)), 16)
            if n > 1:
                m.opt.timestep = cfg.timestep / n
            for _ in range(n):
                mujoco.mj_step(m, d)
                threads.after_step(d)
                if threads.n_engaged:
                    self.released += threads.release_turned_out(d)
            m.opt.timestep = cfg.timestep

    def _sync_observables(self) -> None:
        """Bring poses, velocities and contacts in line with the integrated state, so that what
        is observed (and recorded) is exactly what :meth:`set_state` of the same state gives.

        Only the position/velocity stages and collision detection: a full ``mj_forward`` here
        would also re-solve the constraints and, measured, slow the following steps by half.
        """
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        mujoco.mj_collision(m, d)

    MAX_TURN_PER_STEP = 0.05  # rad

    _BAD = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC)

    def _warnings(self) -> int:
        return sum(int(self.data.warning[w].number) for w in self._BAD)

    def _check_stable(self, warnings_before: int) -> None:
        # MuJoCo checks positions, velocities and accelerations every step and resets the data
        # when they are non-finite or huge; its warning counters say that it happened. The
        # counters are cleared whenever a state is loaded (reset, set_state), so a later
        # divergence is always counted; a non-finite state is checked for as well.
        d = self.data
        if self._warnings() > warnings_before or not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
            self.unstable = True
            raise SimulationUnstable("physics diverged (non-finite or huge positions, velocities or accelerations)")

    def _clear_warnings(self) -> None:
        for w in self._BAD:
            self.data.warning[w].number = 0
            self.data.warning[w].lastinfo = 0

    # ---------------------------------------------------------------- reading
    def part_poses(self) -> np.ndarray:
        """``(P, 4, 4)`` world poses of the parts."""
        d = self.data
        out = np.tile(np.eye(4), (len(self.part_bodies), 1, 1))
        out[:, :3, :3] = d.xmat[self.part_bodies].reshape(-1, 3, 3)
        out[:, :3, 3] = d.xpos[self.part_bodies]
        return out

    def contact_poses(self) -> np.ndarray:
        """``(C, 4, 4)`` world poses of the contact points (hole centres on the face)."""
        d = self.data
        out = np.tile(np.eye(4), (len(self.hole_sites), 1, 1))
        out[:, :3, :3] = d.site_xmat[self.hole_sites].reshape(-1, 3, 3)
        out[:, :3, 3] = d.site_xpos[self.hole_sites]
        return out

    def ee_pose(self) -> np.ndarray:
        d = self.data
        return make_pose(d.site_xpos[self.tcp_site], d.site_xmat[self.tcp_site].reshape(3, 3))

    def ee_velocity(self) -> np.ndarray:
        """``(6,)`` linear (m/s) and angular (rad/s) velocity of the tool centre, world frame."""
        v = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self.tcp_site, v, 0)
        return np.concatenate([v[3:], v[:3]])

    def gripper_width(self) -> float:
        return self.robot.opening(self.data.qpos[self.finger_qpos])

    def finger_contacts(self) -> np.ndarray:
        """``(P, 2)`` bool: finger (left, right) touches part ``p``."""
        d, m = self.data, self.model
        out = np.zeros((len(self.part_bodies), 2), dtype=bool)
        if d.ncon == 0:
            return out
        g1, g2 = d.contact.geom1[: d.ncon], d.contact.geom2[: d.ncon]
        b1, b2 = m.geom_bodyid[g1], m.geom_bodyid[g2]
        for f, fb in enumerate(self.finger_bodies):
            for ga, bb in ((g2, b1), (g1, b2)):
                parts = self._geom_part[ga[bb == fb]]
                out[parts[parts >= 0], f] = True
        return out

    def assembled_pairs(self) -> dict[int, int]:
        """``{part id: contact id}`` of legs assembled in the hole they are engaged in.

        Equivalent to :func:`qdp.assembly.predicates.assembled_pairs` here, since a peg cannot
        pass a hole's thread entry without engaging, but checks only engaged pairs (the same
        arithmetic as :func:`qdp.assembly.predicates.within_assembly_tolerance`, over a
        stack of the symmetric rotations at once).
        """
        out = {}
        if not self.threads.n_engaged:
            return out
        spec = self.spec
        tol_pos = np.asarray(spec.tolerance.pos)
        base = self.part_bodies[spec.part_id(spec.base)]
        Tb_inv = pose_inv(_body_pose(self.data, base))
        for j, i in enumerate(self.threads.engaged):
            if i < 0:
                continue
            rel = Tb_inv @ _body_pose(self.data, self.part_bodies[i])
            target = spec.contacts[j].pose
            if np.any(np.abs(rel[:3, 3] - target[:3, 3]) > tol_pos):
                continue
            S = self._sym_stack.get(int(i))
            if S is None:
                S = self._sym_stack[int(i)] = np.stack(list(_symmetric_rotations(spec.parts[i].symmetry)))
            cos = np.sum((rel[:3, :3] @ S) * target[:3, :3], axis=1).min(axis=1).max()
            if cos >= spec.tolerance.cos:
                out[int(i)] = j
        return out

    def scene_state(self) -> SceneState:
        return SceneState(
            part_poses=self.part_poses(),
            ee_pose=self.ee_pose(),
            gripper_width=self.gripper_width(),
            finger_contact=self.finger_contacts(),
            engaged=self.threads.engaged.copy(),
            stabilize_target=self.stabilize_target,
        )

    # ------------------------------------------------------------ state I/O
    _STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION

    def get_state(self) -> np.ndarray:
        """Flat ``float64`` vector of the full simulator state: MuJoCo's integration state
        (time, qpos, qvel, act, warm start, ctrl, applied forces, equality activations), the
        thread engagement table, the threads' friction / disarm table and the controller's
        target (pos 3, rot 9, grip 1)."""
        n = mujoco.mj_stateSize(self.model, self._STATE_SPEC)
        s = np.empty(n)
        mujoco.mj_getState(self.model, self.data, s, self._STATE_SPEC)
        ctrl = np.concatenate([self.target_pos, self.target_mat.ravel(), [float(self.grip_closed)]])
        return np.concatenate([s, self.threads.as_array(), self.threads.extra_array(self.data), ctrl])

    @property
    def state_size(self) -> int:
        return mujoco.mj_stateSize(self.model, self._STATE_SPEC) + len(self.threads.holes) * (8 + Threads.EXTRA) + 13

    def set_state(self, state: np.ndarray) -> None:
        """Restore a vector from :meth:`get_state` (same model); raises on a wrong size."""
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (self.state_size,):
            raise ValueError(
                f"state has shape {state.shape}, this simulator's state is ({self.state_size},); "
                "was it saved from another furniture, robot or qdp version?"
            )
        n = mujoco.mj_stateSize(self.model, self._STATE_SPEC)
        mujoco.mj_setState(self.model, self.data, state[:n], self._STATE_SPEC)
        c = len(self.threads.holes) * 8
        e = len(self.threads.holes) * Threads.EXTRA
        self.threads.load_array(self.data, state[n:n + c])
        self.threads.load_extra(self.data, state[n + c:n + c + e])
        t = state[n + c + e:]
        self.target_pos, self.target_mat = t[:3].copy(), t[3:12].reshape(3, 3).copy()
        self.grip_closed = bool(t[12] > 0.5)
        self._clear_warnings()
        mujoco.mj_forward(self.model, self.data)
        self._sync_observables()
        self.unstable = False
        self.released = []
