"""Furniture as an assembly graph, independent of any simulator.

A :class:`FurnitureSpec` lists its parts, the contact points (holes) on them, which parts
attach to which contact points, and the relative pose each attached part takes once assembled,
in the spirit of FurnitureBench's ``assembled_rel_poses``. Frames are those of the
FurnitureBench meshes: for the square table, the tabletop's *y* axis is its thickness axis
(pointing to the face with the holes) and a leg's *y* axis is its long axis (thread at -y).

Adding furniture means writing another ``FurnitureSpec``; nothing here knows about MuJoCo.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from qdp.assembly.transforms import make_pose


class PartKind(str, Enum):
    TABLETOP = "tabletop"
    LEG = "leg"


@dataclass(frozen=True)
class Part:
    """A rigid furniture part.

    Attributes:
        name: unique name, e.g. ``"leg1"``.
        kind: what the part is; simulators pick collision primitives by kind.
        mesh: file name of the FurnitureBench OBJ mesh (inside the furniture's mesh folder).
        half_extents: ``(3,)`` half sizes of the part's bounding box in its own frame, m.
        mass: kg.
        friction: sliding friction coefficient against other parts.
        symmetry: order of the part's rotational symmetry about its own *y* axis (4 for a
            square leg or tabletop): rotations by ``2*pi/symmetry`` give the same shape.
        bbox_center: ``(3,)`` centre of the bounding box in the part frame, m (a leg's mesh
            is not centred along its axis).
    """

    name: str
    kind: PartKind
    mesh: str
    half_extents: tuple[float, float, float]
    mass: float
    friction: float
    symmetry: int = 1
    bbox_center: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ContactPoint:
    """A place on a base part where another part attaches (a threaded hole).

    ``pose`` is the ``(4, 4)`` pose of the contact in the base part's frame; its *y* axis is
    the hole axis, pointing out of the face.
    """

    name: str
    part: str
    pose: np.ndarray = field(compare=False, repr=False)


@dataclass(frozen=True)
class ThreadSpec:
    """A screw joint between a peg and a hole.

    Attributes:
        pitch: axial advance per turn, m.
        turns_to_seat: turns from first engagement of the thread to seated.
        peg_length: length of the threaded peg, m.
        peg_radius: collision radius of the peg, m.
        hole_radius: half-width of the hole's aperture, m (``> peg_radius``: the clearance).
        handedness: ``+1`` right-handed (screwing in turns clockwise seen from the hole's
            face, a negative rotation about the hole's *y* axis), ``-1`` left-handed.
    """

    pitch: float = 0.010
    turns_to_seat: float = 1.9
    peg_length: float = 0.025
    peg_radius: float = 0.0095
    hole_radius: float = 0.0110
    handedness: int = 1

    @property
    def engage_height(self) -> float:
        """Axial distance (m) from seated to the thread entry."""
        return self.pitch * self.turns_to_seat


@dataclass(frozen=True)
class AssemblyTolerance:
    """FurnitureBench's assembled check: per-axis position error and rotation-column cosines.

    The defaults are the simulation values of REFERENCE.md: each component of the relative
    position within 5 mm of the target and each column of the relative rotation with cosine
    similarity at least 0.94 (about 20 degrees) to the target's.
    """

    pos: tuple[float, float, float] = (0.005, 0.005, 0.005)
    cos: float = 0.94


@dataclass(frozen=True)
class FurnitureSpec:
    """An assembly graph.

    Attributes:
        name: ``"square_table"``, ``"one_leg"``...
        mesh_dir: folder of the meshes inside the ``furniture_bench`` package assets.
        parts: all parts; index ``i`` in this tuple is the part id used everywhere.
        contacts: all contact points; index ``j`` is the contact id.
        base: name of the part the others attach to.
        attachable: names of parts that may be attached, in their default order.
        targets: names of parts that must be assembled for the task to succeed.
        thread: the screw joint used by every contact.
        tolerance: the assembled check.
    """

    name: str
    mesh_dir: str
    parts: tuple[Part, ...]
    contacts: tuple[ContactPoint, ...]
    base: str
    attachable: tuple[str, ...]
    targets: tuple[str, ...]
    thread: ThreadSpec = ThreadSpec()
    tolerance: AssemblyTolerance = AssemblyTolerance()

    def part_id(self, name: str) -> int:
        for i, p in enumerate(self.parts):
            if p.name == name:
                return i
        raise KeyError(f"unknown part {name!r}; {self.name} has {[p.name for p in self.parts]}")

    def contact_id(self, name: str) -> int:
        for j, c in enumerate(self.contacts):
            if c.name == name:
                return j
        raise KeyError(
            f"unknown contact point {name!r}; {self.name} has {[c.name for c in self.contacts]}"
        )

    def part(self, name: str) -> Part:
        return self.parts[self.part_id(name)]

    def assembled_rel_pose(self, part: str, contact: str) -> np.ndarray:
        """Pose ``(4, 4)`` of ``part`` in the base frame when assembled into ``contact``.

        For a leg, the assembled pose puts its frame at the hole, rotations equal (the leg's
        *y* axis along the hole axis) and the peg's end ``thread.peg_length`` inside the hole.
        """
        c = self.contacts[self.contact_id(contact)]
        if part not in self.attachable:
            raise KeyError(f"part {part!r} does not attach to anything in {self.name}")
        return c.pose.copy()

    @property
    def peg_end_offset(self) -> float:
        """Distance (m) from a leg's frame origin to its peg's end, along the leg's -y axis."""
        leg = next(p for p in self.parts if p.kind == PartKind.LEG)
        return leg.half_extents[1] - leg.bbox_center[1]

    def contact_mouth(self, j: int) -> np.ndarray:
        """``(3,)`` position (m, base-part frame) of contact ``j``'s mouth: the hole's centre on
        the base part's face — where the simulator's contact site, and so every observed and
        estimated contact position, lies."""
        c = self.contacts[j]
        x, _, z = (float(v) for v in c.pose[:3, 3])
        return np.array([x, self.part(c.part).half_extents[1], z])

    @property
    def n_parts(self) -> int:
        return len(self.parts)

    @property
    def n_contacts(self) -> int:
        return len(self.contacts)


def _square_table(name: str, targets: tuple[str, ...]) -> FurnitureSpec:
    # Figures from FurnitureSim's square_table (REFERENCE.md): tabletop half-width 0.08125 m,
    # half-thickness 0.015625 m; leg half-width 0.015 m, length 0.0875 m (mesh y from
    # -0.05625 to 0.03125); masses 151 g and 23.1 g; part friction 0.15.
    top = Part(
        "tabletop", PartKind.TABLETOP, "square_table_top.obj",
        (0.08125, 0.015625, 0.08125), 0.151, 0.15, symmetry=4,
    )
    legs = tuple(
        Part(
            f"leg{k}", PartKind.LEG, f"square_table_leg{k}.obj",
            (0.015, 0.04375, 0.015), 0.0231, 0.15, symmetry=4, bbox_center=(0.0, -0.0125, 0.0),
        )
        for k in range(1, 5)
    )
    # Hole poses in the tabletop frame, (+-0.05625, 0.046875, +-0.05625), identity rotation.
    # The 0.046875 m is where a *seated* leg's frame sits: the leg frame is 0.05625 m above its
    # peg's end, so the peg ends 9.4 mm below the mid-plane, 25 mm into the 31 mm slab.
    hole_xz = [(-0.05625, -0.05625), (0.05625, -0.05625), (-0.05625, 0.05625), (0.05625, 0.05625)]
    contacts = tuple(
        ContactPoint(f"hole{k + 1}", "tabletop", make_pose([x, 0.046875, z]))
        for k, (x, z) in enumerate(hole_xz)
    )
    return FurnitureSpec(
        name=name,
        mesh_dir="square_table",
        parts=(top,) + legs,
        contacts=contacts,
        base="tabletop",
        attachable=tuple(p.name for p in legs),
        targets=targets,
    )


def square_table() -> FurnitureSpec:
    """The four-leg square table: every leg must be screwed into some hole."""
    return _square_table("square_table", ("leg1", "leg2", "leg3", "leg4"))


def one_leg() -> FurnitureSpec:
    """FurnitureBench's one_leg: the same parts, success when leg 4 is assembled."""
    return _square_table("one_leg", ("leg4",))


FURNITURE = {"square_table": square_table, "one_leg": one_leg}


def get_furniture(name: str) -> FurnitureSpec:
    """Look up a furniture spec by name; unknown names raise with the list of known ones."""
    try:
        return FURNITURE[name]()
    except KeyError:
        raise ValueError(
            f"unknown furniture {name!r}; choose one of {sorted(FURNITURE)}"
        ) from None
