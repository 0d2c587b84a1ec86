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
        self.gains = gains
        self._jac = np.zeros((6, model.nv))
        self._minvjt = np.zeros((6, model.nv))
        self._reg = 1e-6 * np.eye(6)
        kd_pos = 2.0 * gains.damping_ratio * np.sqrt(gains.kp_pos)
        kd_rot = 2.0 * gains.damping_ratio * np.sqrt(gains.kp_rot)
        self._kp = np.array([gains.kp_pos] * 3 + [gains.kp_rot] * 3)
        self._kd = np.array([kd_pos] * 3 + [kd_rot] * 3)
        self._kp_null = gains.kp_null
        self._kd_null = 2.0 * np.sqrt(gains.kp_null)

    def torque(self, target_pos: np.ndarray, target_mat: np.ndarray) -> np.ndarray:
        """Joint torques ``(n,)`` (N m, clipped to the limits) towards the target pose.

        Uses the mass-matrix factorisation of the last physics step (``mj_solveM``), so the
        coupling of the arm with its fingers is exact and nothing is inverted densely.

        Args:
            target_pos: ``(3,)`` world position of the site, m.
            target_mat: ``(3, 3)`` world rotation of the site.
        """
        m, d, g = self.model, self.data, self.gains
        mujoco.mj_jacSite(m, d, self._jac[:3], self._jac[3:], self.site_id)
        mujoco.mj_solveM(m, d, self._minvjt, self._jac)  # rows: M^-1 J^T, transposed
        J = self._jac[:, self.tree_dofs]  # (6, t)
        MinvJt = self._minvjt[:, self.tree_dofs]  # (6, t) = (M^-1 J^T)^T restricted
        Lam = np.linalg.inv(J @ MinvJt.T + self._reg)  # (6, 6) task-space inertia

        e = np.empty(6)
        e[:3] = target_pos - d.site_xpos[self.site_id]
        n = np.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2)
        if n > g.max_pos_error:
            e[:3] *= g.max_pos_error / n
        e[3:] = _rotation_error(target_mat, d.site_xmat[self.site_id].reshape(3, 3))
        n = np.sqrt(e[3] ** 2 + e[4] ** 2 + e[5] ** 2)
        if n > g.max_rot_error:
            e[3:] *= g.max_rot_error / n
        qd = d.qvel[self.tree_dofs]
        v = J @ qd
        acc = self._kp * e - self._kd * v
        # Null space posture torque, projected with the dynamically consistent N^T:
        # N^T tau0 = tau0 - J^T Lam J M^-1 tau0.
        tau0 = np.zeros(len(self.tree_dofs))
        q = d.qpos[self.arm_qpos]
        tau0[self._arm_in_tree] = self._kp_null * (self.null_qpos - q) - self._kd_null * d.qvel[self.arm_dofs]
        tau = J.T @ (Lam @ (acc - MinvJt @ tau0)) + tau0
        out = tau[self._arm_in_tree] + d.qfrc_bias[self.arm_dofs]
        np.clip(out, -self.torque_limits, self.torque_limits, out=out)
        return out


def _rotation_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Rotation vector ``(3,)`` (world frame) taking ``R`` to ``R_target``."""
    E = R_target @ R.T
    c = min(max((E[0, 0] + E[1, 1] + E[2, 2] - 1.0) / 2.0, -1.0), 1.0)
    w = np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    s = 0.5 * np.sqrt(w[0] ** 2 + w[1] ** 2 + w[2] ** 2)
    if s < 1e-9:
        if c > 0:
            return w / 2.0
        # 180 degrees: axis from the symmetric part.
        B = (E + np.eye(3)) / 2.0
        axis = B[:, int(np.argmax(np.diag(B)))]
        return np.pi * axis / np.linalg.norm(axis)
    return w * (np.arctan2(s, c) / (2.0 * s))
