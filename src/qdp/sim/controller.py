"""Operational-space control (OSC) of the tool-centre pose, written for this project.

``tau = J^T Lambda (Kp e - Kd v) + N^T tau_null + c(q, qdot)`` with ``Lambda`` the task-space
inertia, ``N`` the dynamically consistent null-space projector and ``c`` MuJoCo's bias forces
(gravity, Coriolis). Position and rotation gains are critically damped by default. All arrays
are numpy; one call costs a few tens of microseconds, so the simulator recomputes it every
few physics steps (holding one torque for a whole 100 ms control step tracks badly).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class OSCGains:
    """Gains of the operational-space controller.

    Attributes:
        kp_pos: translational stiffness, 1/s^2 (acceleration per metre of error).
        kp_rot: rotational stiffness, 1/s^2.
        damping_ratio: 1 is critical damping.
        kp_null: null-space posture stiffness, 1/s^2.
        max_pos_error: position error is clipped to this norm, m (limits the force a far
            target produces).
        max_rot_error: rotation error is clipped to this angle, rad.
    """

    kp_pos: float = 400.0
    kp_rot: float = 250.0
    damping_ratio: float = 1.0
    kp_null: float = 10.0
    max_pos_error: float = 0.05
    max_rot_error: float = 0.5


class OperationalSpaceController:
    """Computes arm joint torques that drive a site towards a target pose.

    Args:
        model, data: the MuJoCo model and data.
        arm_dofs: ``(n,)`` dof indices of the arm joints.
        tree_dofs: dof indices of the arm's whole kinematic tree (arm and fingers), used for
            the mass-matrix block.
        site_id: the tool-centre site.
        torque_limits: ``(n,)`` N m.
        null_qpos: ``(n,)`` posture for the null space, rad.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        arm_dofs: np.ndarray,
        tree_dofs: np.ndarray,
        site_id: int,
        torque_limits: np.ndarray,
        null_qpos: np.ndarray,
        gains: OSCGains = OSCGains(),
    ):
        self.model, self.data = model, data
        self.arm_dofs = np.asarray(arm_dofs)
        self.tree_dofs = np.asarray(tree_dofs)
        self._arm_in_tree = np.searchsorted(self.tree_dofs, self.arm_dofs)
        self.site_id = site_id
        self.torque_limits = np.asarray(torque_limits, dtype=np.float64)
        self.null_qpos = np.asarray(null_qpos, dtype=np.float64)
        self.arm_qpos = np.array([model.jnt_qposadr[model.dof_jntid[d]] for d in self.arm_dofs])
        # Joints that turn without limit (the Kinova's 1, 3, 5, 7): their posture error is the
        # shortest angle to the posture, else a wrist wound up by a few screw turns would drag
        # the whole arm (through the torque limits) towards the posture's number of turns.
        self._continuous = ~model.jnt_limited[model.dof_jntid[self.arm_dofs]].astype(bool)
        self.gains = gains
        t = self.tree_dofs
        contiguous = np.array_equal(t, np.arange(t[0], t[-1] + 1))
        self._tree = slice(int(t[0]), int(t[-1]) + 1) if contiguous else t  # views when possible
        self._A = np.zeros((6, 6))
        self._e = np.zeros(6)
        self._y = np.zeros(6)
        self._r = np.zeros(3)
        self._quat = np.zeros(4)
        self._target_pos = np.zeros(3)
        self._target_quat = np.array([1.0, 0.0, 0.0, 0.0])
        self._tau0 = np.zeros(len(t))
        self._reg = 1e-6 * np.eye(6)
        self._neg_limits = -self.torque_limits
        ait = self._arm_in_tree
        if np.array_equal(ait, np.arange(ait[0], ait[-1] + 1)):
            self._arm_in_tree = slice(int(ait[0]), int(ait[-1]) + 1)
        # Views into the MjData buffers, created once (their addresses never change).
        self._xpos = data.site_xpos[site_id]
        self._xmat = data.site_xmat[site_id]
        self._qvel_tree = data.qvel[self._tree]
        a_q, a_d = self.arm_qpos, self.arm_dofs
        self._qpos_arm = data.qpos[a_q[0]:a_q[-1] + 1] if np.array_equal(a_q, np.arange(a_q[0], a_q[-1] + 1)) else None
        self._arm_slice = slice(int(a_d[0]), int(a_d[-1]) + 1) if np.array_equal(a_d, np.arange(a_d[0], a_d[-1] + 1)) else a_d
        self._jac = np.zeros((6, model.nv))
        self._minvjt = np.zeros((6, model.nv))
        kd_pos = 2.0 * gains.damping_ratio * np.sqrt(gains.kp_pos)
        kd_rot = 2.0 * gains.damping_ratio * np.sqrt(gains.kp_rot)
        self._kp = np.array([gains.kp_pos] * 3 + [gains.kp_rot] * 3)
        self._kd = np.array([kd_pos] * 3 + [kd_rot] * 3)
        self._kp_null = gains.kp_null
        self._kd_null = 2.0 * np.sqrt(gains.kp_null)

    def set_target(self, target_pos: np.ndarray, target_mat: np.ndarray) -> None:
        """Target pose of the site: ``(3,)`` world position (m), ``(3, 3)`` world rotation."""
        self._target_pos[:] = target_pos
        mujoco.mju_mat2Quat(self._target_quat, np.ascontiguousarray(target_mat, dtype=np.float64).ravel())

    def torque(self, target_pos: np.ndarray | None = None, target_mat: np.ndarray | None = None) -> np.ndarray:
        """Joint torques ``(n,)`` (N m, clipped to the limits) towards the target pose.

        Uses the mass-matrix factorisation of the last physics step (``mj_solveM``), so the
        coupling of the arm with its fingers is exact, and solves the 6x6 task-space system by
        Cholesky instead of inverting it. A target given here replaces :meth:`set_target`'s.
        """
        if target_pos is not None:
            self.set_target(target_pos, target_mat)
        m, d, g = self.model, self.data, self.gains
        jac, t = self._jac, self._tree
        mujoco.mj_jacSite(m, d, jac[:3], jac[3:], self.site_id)
        mujoco.mj_solveM(m, d, self._minvjt, jac)  # rows of J M^-1
        J = jac[:, t]  # (6, n_tree)
        JMinv = self._minvjt[:, t]
        np.matmul(J, JMinv.T, out=self._A)  # Lambda^-1
        self._A += self._reg
        mujoco.mju_cholFactor(self._A, 0.0)

        e = self._e
        np.subtract(self._target_pos, self._xpos, out=e[:3])
        n = np.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
        if n > g.max_pos_error:
            e[:3] *= g.max_pos_error / n
        # Orientation error as a rotation vector: q_cur * quat(r) = q_target, r in the site
        # frame, rotated into the world frame.
        R = self._xmat
        mujoco.mju_mat2Quat(self._quat, R)
        mujoco.mju_subQuat(self._r, self._target_quat, self._quat)
        e[3:] = R.reshape(3, 3) @ self._r
        n = np.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5])
        if n > g.max_rot_error:
            e[3:] *= g.max_rot_error / n
        v = J @ self._qvel_tree
        acc = self._kp * e - self._kd * v
        # Null-space posture torque projected with the dynamically consistent N^T:
        # N^T tau0 = tau0 - J^T Lambda J M^-1 tau0.
        tau0 = self._tau0
        q = self._qpos_arm if self._qpos_arm is not None else d.qpos[self.arm_qpos]
        err = self.null_qpos - q
        if self._continuous.any():
            err = err.copy()
            err[self._continuous] = (err[self._continuous] + np.pi) % (2.0 * np.pi) - np.pi
        tau0[self._arm_in_tree] = self._kp_null * err - self._kd_null * d.qvel[self._arm_slice]
        mujoco.mju_cholSolve(self._y, self._A, acc - JMinv @ tau0)
        tau = J.T @ self._y + tau0
        out = tau[self._arm_in_tree] + d.qfrc_bias[self._arm_slice]
        np.minimum(out, self.torque_limits, out=out)
        np.maximum(out, self._neg_limits, out=out)
        return out
