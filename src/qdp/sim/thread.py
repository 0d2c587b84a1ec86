"""The screw thread: when a leg's peg comes down on a hole's thread entry coaxial with it, the
thread catches; from then on the leg can only move helically relative to the tabletop, and
only a torque about its axis moves it: the thread is self-locking under axial load, as a real
10 mm-pitch thread in wood or plastic is.

Mechanism (built by :mod:`qdp.sim.scene`): per hole a hidden, light *nut* body, child of the
tabletop, whose hinge and slide joints along the hole axis are coupled at the pitch by a joint
equality (``hinge = slide / k``, ``k = pitch / 2 pi``); per (leg, hole) pair an inactive weld
from nut to leg; per hole a lock (below). MuJoCo solves all of it in one constraint problem;
nothing is integrated here.

Friction (:class:`ThreadFriction`): Coulomb friction on the thread flanks, stick and slip.
The coupling's constraint force *is* the flank load: it carries the axial force between leg
and tabletop (``axial = |lambda| / k``), and the friction limit is
``c0 + mu r_m |axial|``, so the torque needed to turn a leg grows with the axial load like a
real thread's (``T = F r_m (mu +- tan(lead))`` to first order). With ``mu r_m > k`` (friction
angle above the lead angle: 16.7 > 10.6 degrees) an axial force alone can never reach the
limit: the thread is self-locking.

*Stick* is a position-level joint equality per hole (``<name>_lock``: hinge = the angle where
it stuck), solved by MuJoCo with the rest; it does not creep. MuJoCo's own friction loss, a
velocity-level soft constraint, creeps under load in proportion to load / inertia, which for
a 23 g leg with the 1e-3 kg m2 armature that once hid it was 5 mm in 2 s at 10 N. *Slip*: when
the lock's solved torque exceeds the limit computed from the same solve, the lock is switched
off and the hinge gets a friction loss equal to the limit (the kinetic friction, updated every
physics step from that step's flank load); when the solver finds the friction loss no longer
saturated (the thread would stand still), the lock is switched on again where the hinge is.
:meth:`Threads.after_step` does this after every physics step while a thread slides; while
every engaged thread is stuck the simulator steps a whole control chunk (``osc_every`` steps)
in C and checks for slip at its end, so a thread starts to slip up to 20 ms late (it never
creeps). Free holes keep their nut locked at the thread entry. A drag ``drag * omega**2`` on
the hinge bounds the spin a large torque gives a 23 g leg, and the simulator splits physics
steps while anything spins faster than 0.05 rad a step (a weld between two free bodies cannot
be followed beyond that: random 20 N / 0.5 N m wrenches tumble the whole assembly).
An engaged leg's body geoms stop touching the tabletop they are welded to
(:data:`qdp.sim.robots.ENGAGED_BIT`); the seat is the slide's lower limit. The lock states, lock angles and friction
losses are part of the saved state, so a restored state steps on exactly as the original.

Engagement (:meth:`Threads.update`, every ``osc_every`` physics steps):

1. the peg end rests on the hole's thread-entry floor (within ``ENGAGE_BAND`` of its top), its
   axis within ``ENGAGE_MAX_TILT`` (3 degrees) of the hole axis and within ``capture_radius``
   of it, the hole free and not disarmed for this leg (below);
2. the nut is placed on its helix at the thread phase nearest below the leg's height that
   seats the (square) leg aligned with the tabletop's edges (at most a quarter pitch lower);
3. the weld is written *coaxial*: the leg's axis on the hole axis, its height on the nut's
   (the leg's yaw is kept, to a symmetry turn), so the weld pulls the leg into line over a few
   physics steps as a real thread's first turn does, and it seats exactly. The peg's own
   contacts are switched off while engaged.

Disengagement: turned back out past the thread's start (the nut's slide above
``engage_height + DISENGAGE_ABOVE``), the weld is switched off, the peg's contacts on, and the
(leg, hole) pair is *disarmed*: it cannot catch again until the leg is lifted clear of the
entry (``REARM_LIFT``) or turned in the screwing direction by ``REARM_TURN`` — as a real thread
clicks over its start when turned further out, and catches again when turned in.

The engagement table (:meth:`Threads.as_array`, 8 numbers a hole) and the friction / disarm
table (:meth:`Threads.extra_array`, 5 a hole) are part of the simulator state.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from qdp.assembly.furniture import FurnitureSpec
from qdp.assembly.transforms import pose_inv
from qdp.sim.robots import ENGAGED_BIT, PART_BIT


@dataclass(frozen=True)
class ThreadFriction:
    """Friction of the thread flanks (Coulomb) and the engagement tolerances.

    Attributes:
        mu: flank friction coefficient (wood or plastic on wood: 0.25-0.5); with the flank
            angle folded in.
        mean_radius: thread mean radius, m (the peg radius less half a thread depth).
        base: torque (N m) needed to turn an engaged leg under no axial load (the fit's
            preload); well below the ~0.01 N m that turns the 151 g tabletop on the table.
        damping: viscous thread friction, N m s / rad.
        drag: a drag torque ``drag * omega**2`` (N m s2 / rad2, applied as damping that grows
            with the speed): negligible at screwing speeds (6e-4 N m at 2.5 rad/s), it keeps
            a light leg driven by a large torque below ~70 rad/s, beyond which a 2 ms step
            cannot follow the weld (0.1 N m on a free 23 g leg would spin it past 700 rad/s).
        max_tilt: largest angle (rad) between peg and hole axes at which the thread catches.
        engage_band: ``(below, above)`` m: the peg end must be this close to the entry floor's
            top for the thread to catch (it rests on the floor).
        disengage_above: m, the nut's slide above the thread entry at which a leg turned back
            out disengages.
        rearm_lift: m above the entry floor the peg end must rise before a disengaged leg can
            catch again in the same hole ...
        rearm_turn: ... or rad it must be turned in the screwing direction.
    """

    mu: float = 0.3
    mean_radius: float = 0.0085
    base: float = 0.002
    damping: float = 2e-4
    drag: float = 2e-5
    max_tilt: float = float(np.deg2rad(3.0))
    engage_band: tuple[float, float] = (0.001, 0.0005)
    disengage_above: float = 0.001
    rearm_lift: float = 0.003
    rearm_turn: float = float(np.deg2rad(30.0))


THREAD_FRICTION = ThreadFriction()


@dataclass
class ThreadIds:
    """Simulator ids of one hole's thread."""

    nut_body: int
    turn_qpos: int
    slide_qpos: int
    turn_dof: int
    slide_dof: int
    welds: dict[int, int]  # part id -> equality id
    coupling: int  # equality id of the hinge-slide coupling
    lock: int  # equality id of the hinge lock (stick)


class Threads:
    """Engagement logic and flank friction of every hole of one furniture in one MuJoCo model."""

    def __init__(self, model: mujoco.MjModel, spec: FurnitureSpec, part_bodies: np.ndarray,
                 friction: ThreadFriction = THREAD_FRICTION):
        self.model, self.spec = model, spec
        self.friction = friction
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
                    model.equality(f"{c.name}_thread").id,
                    model.equality(f"{c.name}_lock").id,
                )
            )
        # The couplings are the first equalities and always active, so their constraint rows
        # are the first rows of every step's constraint problem (MuJoCo orders rows by type,
        # equalities first, then by id): coupling j's force is efc_force[j].
        # The locks follow as equalities C..2C-1: the rows of the active ones come next.
        C = len(self.holes)
        ids = [h.coupling for h in self.holes] + [h.lock for h in self.holes]
        if ids != list(range(2 * C)):
            raise RuntimeError(f"thread couplings and locks must be equalities 0..{2 * C - 1}, got {ids}")
        self.locks = np.array([h.lock for h in self.holes])
        self._lock_ids = [int(h.lock) for h in self.holes]
        self._turn_dofs = [int(h.turn_dof) for h in self.holes]
        self._slide_qpos = [int(h.slide_qpos) for h in self.holes]
        self._handedness = int(spec.thread.handedness)
        if np.any(np.delete(model.dof_frictionloss, self._turn_dofs) > 0) or model.ntendon:
            raise RuntimeError("after_step's row count assumes the nut hinges are the only dofs with friction loss")
        self.turn_dofs = np.array([h.turn_dof for h in self.holes])
        self.slide_qpos = np.array([h.slide_qpos for h in self.holes])
        # friction loss per unit coupling force (torque units): mu r_m / k
        self.load_gain = friction.mu * friction.mean_radius / self.k
        self.peg_end_sites = np.array([model.site(f"{spec.parts[i].name}_peg_end").id for i in self.legs])
        self.hole_sites = np.array([model.site(c.name).id for c in spec.contacts])
        # Geoms switched off while engaged: the peg and its foot.
        self.peg_geoms = {
            i: [model.geom(f"{spec.parts[i].name}_{g}").id for g in ("peg", "foot")] for i in self.legs
        }
        self._peg_contype = {i: [int(model.geom_contype[g]) for g in gs] for i, gs in self.peg_geoms.items()}
        self._peg_conaff = {i: [int(model.geom_conaffinity[g]) for g in gs] for i, gs in self.peg_geoms.items()}
        # Body geoms of each leg (contype PART): while engaged, contype ENGAGED instead and no
        # PART affinity, so they stop touching the tabletop (see qdp.sim.robots.ENGAGED_BIT).

        self._part_bit, self._engaged_bit = PART_BIT, ENGAGED_BIT
        self.body_geoms = {
            i: [int(g) for g in np.flatnonzero((model.geom_bodyid == part_bodies[i]) & (model.geom_contype == PART_BIT))]
            for i in self.legs
        }
        self._body_conaff = {i: [int(model.geom_conaffinity[g]) for g in gs] for i, gs in self.body_geoms.items()}
        th = spec.thread
        self.peg_end = spec.peg_end_offset
        self.seat_y = np.array([c.pose[1, 3] for c in spec.contacts])
        self.hole_xz = np.array([[c.pose[0, 3], c.pose[2, 3]] for c in spec.contacts])
        self.capture_radius = th.hole_radius - th.peg_radius + 5e-4
        self.s_off = th.engage_height + friction.disengage_above
        C = len(spec.contacts)
        self.engaged = -np.ones(C, dtype=np.int64)
        self.relpose = np.zeros((C, 7))
        self.disarmed = -np.ones(C, dtype=np.int64)  # leg that may not catch again (yet), or -1
        self.disarm_yaw = np.zeros(C)  # its yaw (rad, about the hole axis) when it came out
        self.n_engaged = 0
        self._engaged_holes: list[int] = []
        self.load = np.zeros(C)  # axial flank load (N) of the last physics step

    # ------------------------------------------------------------------ state
    def clear(self, data: mujoco.MjData) -> None:
        """Disengage everything and park every nut at the thread entry."""
        for j, h in enumerate(self.holes):
            for eq in h.welds.values():
                data.eq_active[eq] = 0
            self._park(data, j)
        self.engaged[:] = -1
        self.relpose[:] = 0
        self.disarmed[:] = -1
        self.disarm_yaw[:] = 0.0
        self._apply_collisions()

    def _park(self, data: mujoco.MjData, j: int) -> None:
        h = self.holes[j]
        s = self.spec.thread.engage_height
        data.qpos[h.slide_qpos] = s
        data.qpos[h.turn_qpos] = s / self.k
        data.qvel[h.slide_dof] = data.qvel[h.turn_dof] = 0.0
        self.model.dof_damping[h.turn_dof] = self.friction.damping
        self._lock(data, j)

    def as_array(self) -> np.ndarray:
        """``(C * 8,)`` engagement table: per hole the engaged part id (or -1) and the weld's
        relative pose (pos, quat)."""
        return np.concatenate([self.engaged[:, None].astype(np.float64), self.relpose], axis=1).ravel()

    def load_array(self, data: mujoco.MjData, arr: np.ndarray) -> None:
        """Restore an engagement table written by :meth:`as_array`. A hole whose leg changes
        (or that is free) is locked where its nut is now (see :meth:`load_extra`)."""
        arr = np.asarray(arr, dtype=np.float64).reshape(len(self.holes), 8)
        before = self.engaged.copy()
        self.engaged = arr[:, 0].round().astype(np.int64)
        self.relpose = arr[:, 1:].copy()
        for j, h in enumerate(self.holes):
            for i, eq in h.welds.items():
                active = self.engaged[j] == i
                if active:
                    self._write_weld(eq, self.relpose[j])
                data.eq_active[eq] = int(active)
            if self.engaged[j] < 0 or self.engaged[j] != before[j]:
                self._lock(data, j)
                if self.engaged[j] < 0:
                    self.model.dof_damping[h.turn_dof] = self.friction.damping
        self._apply_collisions()

    EXTRA = 5

    def extra_array(self, data: mujoco.MjData) -> np.ndarray:
        """``(C * 5,)``: per hole the hinge's friction loss for the next step (N m), whether it
        is locked (stuck), the lock angle (rad), the disarmed leg (or -1) and its yaw when it
        came out."""
        m = self.model
        return np.stack([m.dof_frictionloss[self.turn_dofs], np.asarray(data.eq_active[self.locks], dtype=np.float64),
                         m.eq_data[self.locks, 0], self.disarmed.astype(np.float64), self.disarm_yaw],
                        axis=1).ravel()

    def load_extra(self, data: mujoco.MjData, arr: np.ndarray) -> None:
        """Restore a table written by :meth:`extra_array` (after :meth:`load_array`)."""
        arr = np.asarray(arr, dtype=np.float64).reshape(len(self.holes), self.EXTRA)
        m = self.model
        m.dof_frictionloss[self.turn_dofs] = arr[:, 0]
        data.eq_active[self.locks] = (arr[:, 1] > 0.5).astype(data.eq_active.dtype)
        m.eq_data[self.locks, 0] = arr[:, 2]
        self.disarmed = arr[:, 3].round().astype(np.int64)
        self.disarm_yaw = arr[:, 4].copy()
        # the drag's damping is a function of the hinge speed, as after_step left it
        f = self.friction
        for j, dof in enumerate(self.turn_dofs):
            m.dof_damping[dof] = f.damping + (f.drag * abs(data.qvel[dof]) if self.engaged[j] >= 0 else 0.0)

    def _lock(self, data: mujoco.MjData, j: int) -> None:
        """Stick: lock hole ``j``'s hinge where it is now, no friction loss row. The angle is
        kept inside the slide's range (the soft seat lets the slide dip a fraction of a
        millimetre below it): a lock below the seat would fight the seat's limit through the
        coupling with forces of kilonewtons."""
        h = self.holes[j]
        lo, hi = self.model.jnt_range[self.model.dof_jntid[h.slide_dof]]
        self.model.eq_data[h.lock, 0] = np.clip(data.qpos[h.turn_qpos], lo / self.k, hi / self.k)
        data.eq_active[h.lock] = 1
        self.model.dof_frictionloss[h.turn_dof] = 0.0

    def _apply_collisions(self) -> None:
        engaged = set(int(i) for i in self.engaged if i >= 0)
        self.n_engaged = len(engaged)
        self._engaged_holes = [int(j) for j in np.flatnonzero(self.engaged >= 0)]
        for i, gs in self.peg_geoms.items():
            on = i not in engaged
            for g, ct, ca in zip(gs, self._peg_contype[i], self._peg_conaff[i]):
                self.model.geom_contype[g] = ct if on else 0
                self.model.geom_conaffinity[g] = ca if on else 0
            for g, ca in zip(self.body_geoms[i], self._body_conaff[i]):
                self.model.geom_contype[g] = self._part_bit if on else self._engaged_bit
                self.model.geom_conaffinity[g] = ca if on else ca & ~self._part_bit

    def _write_weld(self, eq: int, rel: np.ndarray) -> None:
        ed = self.model.eq_data[eq]
        ed[:] = 0.0
        ed[3:6] = rel[:3]
        ed[6:10] = rel[3:7]
        ed[10] = 1.0  # torque scale

    # --------------------------------------------------------------- friction
    _EQ = int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)
    _FRICTION = int(mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)
    _INTERIOR = int(mujoco.mjtConstraintState.mjCNSTRSTATE_QUADRATIC)

    def after_step(self, data: mujoco.MjData) -> None:
        """After a physics step: stick or slip each engaged thread from the forces that step
        solved (see the module doc). Plain Python on a handful of scalars: it runs after
        every physics step while a thread slides."""
        eng = self._engaged_holes
        if not eng:
            return
        C = len(self.holes)
        f, m = self.friction, self.model
        force, active, qvel = data.efc_force, data.eq_active, data.qvel
        frictionloss = m.dof_frictionloss
        # Constraint rows of this step, in MuJoCo's order: couplings (always active), active
        # locks, active welds (6 rows), then dof friction of the sliding hinges in dof order.
        lock_row, row, n_welds = {}, C, 0
        for j in range(C):
            if active[self._lock_ids[j]]:
                lock_row[j] = row
                row += 1
        for j in eng:
            n_welds += 1  # one active weld per engaged hole
        row += 6 * n_welds
        friction_row = {}
        for j in range(C):
            if frictionloss[self._turn_dofs[j]] > 0.0:
                friction_row[j] = row
                row += 1
        if row > data.nefc:
            return  # not this step's constraints: MuJoCo reset the data after a divergence
        for j in eng:
            lam = abs(force[j])
            self.load[j] = lam / self.k
            limit = f.base + self.load_gain * lam
            dof = self._turn_dofs[j]
            w = qvel[dof]
            m.dof_damping[dof] = f.damping + f.drag * (w if w > 0 else -w)
            if j in lock_row:
                lam_lock = force[lock_row[j]]
                # Seated, a torque screwing further in only clamps the seat: it never slips.
                if lam_lock * self._handedness > 0 and data.qpos[self._slide_qpos[j]] < 1e-4:
                    continue
                if abs(lam_lock) > limit:  # slip
                    active[self._lock_ids[j]] = 0
                    frictionloss[dof] = limit
            else:
                r = friction_row.get(j)
                if r is not None and data.efc_state[r] == self._INTERIOR:  # would stand still: stick
                    self._lock(data, j)
                else:
                    frictionloss[dof] = limit

    def all_stuck(self, data: mujoco.MjData) -> bool:
        """Every engaged thread is locked (none slides)."""
        active = data.eq_active
        for j in self._engaged_holes:
            if not active[self._lock_ids[j]]:
                return False
        return True

    def flank_load(self, contact: int) -> float:
        """Axial force (N) the thread of ``contact`` carried in the last physics step."""
        return float(self.load[contact])

    # ------------------------------------------------------------- engagement
    def release_turned_out(self, data: mujoco.MjData) -> list[tuple[int, int]]:
        """Disengage every leg turned back out past the thread's start; returns those
        ``(part id, contact id)`` pairs."""
        out = []
        qpos = data.qpos
        for j in self._engaged_holes:
            if qpos[self._slide_qpos[j]] > self.s_off:
                out.append((int(self.engaged[j]), j))
        for i, j in out:
            self.disengage(data, j)
        return out

    def update(self, data: mujoco.MjData) -> list[tuple[int, int]]:
        """Re-arm disarmed pairs and engage every leg whose peg sits aligned on a free hole's
        thread entry.

        Uses the body poses in ``data`` (``xpos``/``xmat``). Returns the new
        ``(part id, contact id)`` engagements.
        """
        # Fast path: no free leg's peg end within 3 cm of a hole's face centre.
        if self.n_engaged == len(self.legs):
            return []
        free = [k for k, i in enumerate(self.legs) if i not in self.engaged] if self.n_engaged else slice(None)
        ends = data.site_xpos[self.peg_end_sites[free]]
        faces = data.site_xpos[self.hole_sites]
        d2 = ((ends[:, None, :] - faces[None, :, :]) ** 2).sum(-1)
        if d2.min() > 0.03**2:
            if (self.disarmed >= 0).any():
                self.disarmed[:] = -1  # every peg is far from every hole: lifted clear
            return []
        new = []
        Tb = _body_pose(data, self.part_bodies[self.base])
        Tb_inv = pose_inv(Tb)
        th, f = self.spec.thread, self.friction
        for i in self.legs:
            if i in self.engaged:
                continue
            Tl = Tb_inv @ _body_pose(data, self.part_bodies[i])  # leg in tabletop frame
            axis = Tl[:3, 1]
            end = Tl[:3, 3] - self.peg_end * axis
            dxz = np.hypot(end[0] - self.hole_xz[:, 0], end[2] - self.hole_xz[:, 1])
            j = int(np.argmin(dxz))
            height = Tl[1, 3] - self.seat_y[j]  # leg frame height above seated, along the axis
            if self.disarmed[j] == i:
                yaw = np.arctan2(Tl[0, 2], Tl[2, 2])
                turned_in = -th.handedness * _wrap(yaw - self.disarm_yaw[j])
                if height > th.engage_height + f.rearm_lift or dxz[j] > th.hole_radius or turned_in > f.rearm_turn:
                    self.disarmed[j] = -1
                else:
                    continue
            if axis[1] < np.cos(f.max_tilt):
                continue
            if dxz[j] > self.capture_radius or self.engaged[j] >= 0:
                continue
            if not (th.engage_height - f.engage_band[0] <= height <= th.engage_height + f.engage_band[1]):
                continue
            self._engage(data, i, j, Tl, height)
            new.append((i, j))
        return new

    def _engage(self, data, i: int, j: int, Tl: np.ndarray, height: float) -> None:
        h = self.holes[j]
        sym = 2.0 * np.pi / self.spec.parts[i].symmetry
        # Leg yaw about the hole axis, relative to the tabletop (rotation about +y).
        yaw = np.arctan2(Tl[0, 2], Tl[2, 2])
        # Nut angle theta = yaw + n * sym (so the leg seats aligned), slide = k * theta <= height.
        n = np.floor((height / self.k - yaw) / sym)
        theta = yaw + n * sym
        s = self.k * theta
        while s < 0:
            theta += sym
            s = self.k * theta
        data.qpos[h.turn_qpos] = theta
        data.qpos[h.slide_qpos] = s
        data.qvel[h.turn_dof] = data.qvel[h.slide_dof] = 0.0
        # Coaxial weld: the leg's frame at the nut's, turned by yaw - theta (= -n symmetry
        # turns) about the axis; the solver pulls the leg into line.
        a = yaw - theta
        self.relpose[j] = np.array([0.0, 0.0, 0.0, np.cos(a / 2), 0.0, np.sin(a / 2), 0.0])
        self._write_weld(h.welds[i], self.relpose[j])
        data.eq_active[h.welds[i]] = 1
        self._lock(data, j)
        self.engaged[j] = i
        self._apply_collisions()

    def disengage(self, data: mujoco.MjData, contact: int) -> None:
        """Release the leg engaged in ``contact`` (weld off, peg contacts on); the pair is
        disarmed until the leg is lifted clear or turned in (see the module doc)."""
        j = int(contact)
        i = int(self.engaged[j])
        if i < 0:
            return
        h = self.holes[j]
        data.eq_active[h.welds[i]] = 0
        Tl = pose_inv(_body_pose(data, self.part_bodies[self.base])) @ _body_pose(data, self.part_bodies[i])
        self.disarmed[j] = i
        self.disarm_yaw[j] = float(np.arctan2(Tl[0, 2], Tl[2, 2]))
        self.engaged[j] = -1
        self.relpose[j] = 0.0
        self._park(data, j)
        self._apply_collisions()

    def height_above_seat(self, data: mujoco.MjData, contact: int) -> float:
        """Nut slide (m above seated) of an engaged hole."""
        return float(data.qpos[self.holes[contact].slide_qpos])


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)


def _body_pose(data: mujoco.MjData, body: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = data.xmat[body].reshape(3, 3)
    T[:3, 3] = data.xpos[body]
    return T
