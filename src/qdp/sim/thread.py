"""The screw thread: when a leg's peg enters a hole aligned, it engages and can only move
helically relative to the tabletop until it seats.

Mechanism (built by :mod:`qdp.sim.scene`): per hole a hidden nut body, child of the tabletop,
whose hinge and slide joints along the hole axis are coupled at the pitch by a tendon
equality; per (leg, hole) pair an inactive weld from nut to leg. Engagement:

1. the peg end rests on the hole's thread-entry floor, inside the aperture, the peg axis
   within ``ThreadSpec.max_tilt`` of the hole axis, the hole free;
2. the nut is placed on its helix so that its slide equals the leg's current height above
   seated, rounded up to the thread phase that seats the (square) leg aligned with the
   tabletop's edges: at most a quarter pitch, so the leg seats up to 2.5 mm high, inside
   FurnitureBench's 5 mm tolerance;
3. the weld is written with the *current* nut-to-leg pose (nothing is pulled closed) and
   switched on, and the peg's own contacts are switched off.

The engagement table is part of the simulator state (:meth:`ThreadState.as_array`) so that a
saved state restores an engaged leg exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from qdp.assembly.furniture import FurnitureSpec
from qdp.assembly.transforms import mat_to_quat, pose_inv


@dataclass
class ThreadIds:
    """Simulator ids of one hole's thread."""

    nut_body: int
    turn_qpos: int
    slide_qpos: int
    turn_dof: int
    slide_dof: int
    welds: dict[int, int]  # part id -> equality id


class Threads:
    """Engagement logic of every hole of one furniture in one MuJoCo model."""

    def __init__(self, model: mujoco.MjModel, spec: FurnitureSpec, part_bodies: np.ndarray):
        self.model, self.spec = model, spec
        self.part_bodies = part_bodies
        self.base = spec.part_id(spec.base)
        self.legs = [spec.part_id(n) for n in spec.attachable]
        self.k = spec.thread.pitch / (2.0 * np.pi)
        self.holes: list[ThreadIds] = []
        for c in spec.contacts:
            turn = model.joint(f"{c.name}_turn")
            slide = model.joint(f"{c.name}_slide")
            welds = {i: model.equality(f"weld_{spec.parts[i].name}_{c.name}").id for i in self.legs}
            self.holes.append(
                ThreadIds(
                    model.body(f"{c.name}_nut").id,
                    int(turn.qposadr[0]), int(slide.qposadr[0]),
                    int(turn.dofadr[0]), int(slide.dofadr[0]), welds,
                )
            )
        self.peg_end_sites = np.array([model.site(f"{spec.parts[i].name}_peg_end").id for i in self.legs])
        self.hole_sites = np.array([model.site(c.name).id for c in spec.contacts])
        # Geoms switched off while engaged: the peg and its foot.
        self.peg_geoms = {
            i: [model.geom(f"{spec.parts[i].name}_{g}").id for g in ("peg", "foot")] for i in self.legs
        }
        self._peg_contype = {i: [int(model.geom_contype[g]) for g in gs] for i, gs in self.peg_geoms.items()}
        self._peg_conaff = {i: [int(model.geom_conaffinity[g]) for g in gs] for i, gs in self.peg_geoms.items()}
        th = spec.thread
        self.peg_end = spec.peg_end_offset
        self.seat_y = np.array([c.pose[1, 3] for c in spec.contacts])
        self.hole_xz = np.array([[c.pose[0, 3], c.pose[2, 3]] for c in spec.contacts])
        self.capture_radius = th.hole_radius - th.peg_radius + 5e-4
        self.engaged = -np.ones(len(spec.contacts), dtype=np.int64)
        self.relpose = np.zeros((len(spec.contacts), 7))

    # ------------------------------------------------------------------ state
    def clear(self, data: mujoco.MjData) -> None:
        """Disengage everything and park every nut at the thread entry."""
        for j, h in enumerate(self.holes):
            for eq in h.welds.values():
                data.eq_active[eq] = 0
            s = self.spec.thread.engage_height
            data.qpos[h.slide_qpos] = s
            data.qpos[h.turn_qpos] = s / self.k
            data.qvel[h.slide_dof] = data.qvel[h.turn_dof] = 0.0
        self.engaged[:] = -1
        self.relpose[:] = 0
        self._apply_collisions()

    def as_array(self) -> np.ndarray:
        """``(C * 8,)`` engagement table: per hole the engaged part id (or -1) and the weld's
        relative pose (pos, quat)."""
        return np.concatenate([self.engaged[:, None].astype(np.float64), self.relpose], axis=1).ravel()

    def load_array(self, data: mujoco.MjData, arr: np.ndarray) -> None:
        """Restore an engagement table written by :meth:`as_array`."""
        arr = np.asarray(arr, dtype=np.float64).reshape(len(self.holes), 8)
        self.engaged = arr[:, 0].round().astype(np.int64)
        self.relpose = arr[:, 1:].copy()
        for j, h in enumerate(self.holes):
            for i, eq in h.welds.items():
                active = self.engaged[j] == i
                if active:
                    self._write_weld(eq, self.relpose[j])
                data.eq_active[eq] = int(active)
        self._apply_collisions()

    def _apply_collisions(self) -> None:
        engaged = set(int(i) for i in self.engaged if i >= 0)
        for i, gs in self.peg_geoms.items():
            on = i not in engaged
            for g, ct, ca in zip(gs, self._peg_contype[i], self._peg_conaff[i]):
                self.model.geom_contype[g] = ct if on else 0
                self.model.geom_conaffinity[g] = ca if on else 0

    def _write_weld(self, eq: int, rel: np.ndarray) -> None:
        ed = self.model.eq_data[eq]
        ed[:] = 0.0
        ed[3:6] = rel[:3]
        ed[6:10] = rel[3:7]
        ed[10] = 1.0  # torque scale

    # ------------------------------------------------------------- engagement
    def update(self, data: mujoco.MjData) -> list[tuple[int, int]]:
        """Engage every leg whose peg sits aligned on a free hole's thread entry.

        Uses the body poses in ``data`` (``xpos``/``xmat``). Returns the new
        ``(part id, contact id)`` engagements.
        """
        # Fast path: no peg end within 3 cm of a hole's face centre.
        ends = data.site_xpos[self.peg_end_sites]
        faces = data.site_xpos[self.hole_sites]
        d2 = ((ends[:, None, :] - faces[None, :, :]) ** 2).sum(-1)
        if d2.min() > 0.03**2:
            return []
        new = []
        Tb = _body_pose(data, self.part_bodies[self.base])
        Tb_inv = pose_inv(Tb)
        th = self.spec.thread
        for i in self.legs:
            if i in self.engaged:
                continue
            Tl = Tb_inv @ _body_pose(data, self.part_bodies[i])  # leg in tabletop frame
            axis = Tl[:3, 1]
            if axis[1] < np.cos(th.max_tilt):
                continue
            end = Tl[:3, 3] - self.peg_end * axis
            dxz = np.hypot(end[0] - self.hole_xz[:, 0], end[2] - self.hole_xz[:, 1])
            j = int(np.argmin(dxz))
            if dxz[j] > self.capture_radius or self.engaged[j] >= 0:
                continue
            height = Tl[1, 3] - self.seat_y[j]  # leg frame height above seated, along the axis
            if height > th.engage_height + 1e-3 or height < 0.0:
                continue
            self._engage(data, i, j, Tb, Tl, height)
            new.append((i, j))
        return new

    def _engage(self, data, i: int, j: int, Tb: np.ndarray, Tl: np.ndarray, height: float) -> None:
        h = self.holes[j]
        th = self.spec.thread
        sym = 2.0 * np.pi / self.spec.parts[i].symmetry
        # Leg yaw about the hole axis, relative to the tabletop (rotation about +y).
        yaw = np.arctan2(Tl[0, 2], Tl[2, 2])
        # Nut angle theta = yaw + n * sym (so the leg seats aligned), slide = k * theta <= height.
        n = np.floor((height / self.k - yaw) / sym)
        theta = yaw + n * sym
        s = self.k * theta
        s_max = th.engage_height + 0.004
        while s > s_max:
            theta -= sym
            s = self.k * theta
        while s < 0:
            theta += sym
            s = self.k * theta
        data.qpos[h.turn_qpos] = theta
        data.qpos[h.slide_qpos] = s
        data.qvel[h.turn_dof] = data.qvel[h.slide_dof] = 0.0
        mujoco.mj_kinematics(self.model, data)
        Tn = _body_pose(data, h.nut_body)
        Tleg = _body_pose(data, self.part_bodies[i])
        rel = pose_inv(Tn) @ Tleg
        self.relpose[j] = np.concatenate([rel[:3, 3], mat_to_quat(rel[:3, :3])])
        self._write_weld(h.welds[i], self.relpose[j])
        data.eq_active[h.welds[i]] = 1
        self.engaged[j] = i
        self._apply_collisions()

    def height_above_seat(self, data: mujoco.MjData, contact: int) -> float:
        """Nut slide (m above seated) of an engaged hole."""
        return float(data.qpos[self.holes[contact].slide_qpos])


def _body_pose(data: mujoco.MjData, body: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = data.xmat[body].reshape(3, 3)
    T[:3, 3] = data.xpos[body]
    return T
