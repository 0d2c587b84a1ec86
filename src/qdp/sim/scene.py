"""Generated MJCF of the assembly scene: work table, corner fixture, furniture, robot, cameras.

Layout (world frame, metres): z up, the work-table surface at z = 0, the robot base at the
origin facing +x. FurnitureBench's base-tag frame maps to the world by
``x_world = 0.3015 + y_tag`` and ``y_world = x_tag``, so its workspace
``x_tag in [-0.21, 0.21], y_tag in [0.07, 0.37]`` is ``x in [0.3715, 0.6715]``,
``y in [-0.21, 0.21]`` here. The corner fixture (a front and a left wall) stands at the far
+y corner, where FurnitureBench pushes the tabletop.

Collision geometry is built from primitives (boxes, cylinders), and filtered with five bits
(:mod:`qdp.sim.robots`): ``ROBOT``, ``PART`` (part bodies), ``PEG`` (threaded pegs), ``FOOT``
(a thin square pad at each peg's end) and ``WORLD`` (table, fixture). A peg's cylinder meets
holes, fingers, other pegs and leg bodies; a leg stands on the table on its foot, because
MuJoCo 4.0's cylinder-plane collision loses contacts for a cylinder standing on its end
(with any yaw, or with its axis anti-parallel to the plane normal: the leg sinks). A tabletop has one box that touches everything except pegs, and,
for the pegs only, its slab rebuilt around four square holes with a thread-entry floor in
each. So pegs pass into holes while the rest of the scene sees a plain box, and the number of
contacts stays small.

Thread mechanism (per hole): a hidden *nut* body, child of the tabletop at the seated pose,
with a hinge and a slide joint along the hole axis coupled at the pitch by a fixed tendon held
at zero length by a tendon equality; a weld per (leg, hole) pair, inactive until
:mod:`qdp.sim.thread` switches it on at engagement.
"""

from __future__ import annotations

from dataclasses import dataclass

import re
from pathlib import Path

import numpy as np

from qdp.assembly.furniture import FurnitureSpec, PartKind
from qdp.assembly.transforms import mat_to_quat, quat_to_mat
from qdp.assembly.cell import FixtureSpec
from qdp.assembly.shapes import leg_body_span
from qdp.sim.thread import THREAD_FRICTION
from qdp.sim.robots import ENGAGED_BIT, FOOT_BIT, PART_BIT, PEG_BIT, ROBOT_BIT, WORLD_BIT, RobotSpec
from qdp.sim.shapes import TWIST_ANGLE, variant_mesh

@dataclass(frozen=True)
class CameraSpec:
    """A static camera looking from ``pos`` at ``target`` (world, m), or one on the hand."""

    name: str
    pos: tuple[float, float, float]
    target: tuple[float, float, float]
    fovy: float = 45.0


DEFAULT_CAMERAS = (
    CameraSpec("front", (0.98, -0.12, 0.42), (0.50, 0.0, 0.03)),
    CameraSpec("rear", (0.10, -0.50, 0.55), (0.50, 0.02, 0.03)),
    CameraSpec("left", (0.50, 0.62, 0.42), (0.50, 0.0, 0.03)),
    CameraSpec("right", (0.55, -0.62, 0.40), (0.50, 0.0, 0.03)),
)
WRIST_CAMERA = "wrist"


@dataclass(frozen=True)
class CalibrationBoard:
    """A flat printed calibration board (a ChArUco target) fixed to the hand, for ``qdp calibrate``.

    Rendered only, never touched: a thin textured box with no collisions and no mass, in a body
    that is a child of the hand at exactly the tool-centre site's frame, so its pose in the tool
    frame is ``(pos, quat)`` by construction.

    Attributes:
        texture: path of the PNG of the printed face (any size; its aspect should be ``size``'s).
        size: ``(width, height)`` of the printed face, m: the PNG's columns span ``width``.
        pos: ``(3,)`` centre of the printed face in the tool-centre (TCP) frame, m.
        quat: ``(4,)`` wxyz rotation of the *face frame* in the TCP frame. Face frame (OpenCV's
            board convention): x along the PNG's columns (left to right), y along its rows (top
            to bottom), z into the board, so the printed face is seen by a camera looking along
            +z.
        thickness: of the box, m (it extends behind the face, along +z of the face frame).
    """

    texture: str
    size: tuple[float, float]
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    thickness: float = 0.003

    def __post_init__(self):
        if not Path(self.texture).is_file():
            raise FileNotFoundError(f"calibration board texture {self.texture} does not exist")
        if len(self.size) != 2 or min(self.size) <= 0 or self.thickness <= 0:
            raise ValueError(f"calibration board size {self.size} and thickness {self.thickness} must be positive")


# MuJoCo maps a 2-D texture on a box's +z face with the image's columns along the geom's +x and
# its rows along the geom's -y; the face frame (x right, y down, z into the board) is the geom
# frame turned half a turn about x, its +z face being the printed one (checked on rendered images:
# the board is detected, at the pose this gives, to 0.2 px).
_FACE_IN_GEOM = np.diag([1.0, -1.0, -1.0])


def _board_xml(board: CalibrationBoard) -> tuple[str, str]:
    """(asset XML, geom XML) of a calibration board; the geom goes in a body at the TCP site's frame."""
    R_tf = quat_to_mat(np.asarray(board.quat, dtype=np.float64))
    R_tg = R_tf @ _FACE_IN_GEOM.T  # geom axes in the TCP frame
    w, h, t = float(board.size[0]), float(board.size[1]), float(board.thickness)
    centre = np.asarray(board.pos, dtype=np.float64) + R_tf @ np.array([0.0, 0.0, t / 2])
    asset = (f'<texture name="calibration_board" type="2d" file="{Path(board.texture).resolve()}"/>'
             '<material name="calibration_board" texture="calibration_board" texrepeat="1 1" '
             'texuniform="false" specular="0" shininess="0" reflectance="0" emission="0.25"/>')
    geom = (f'<geom name="calibration_board" type="box" size="{w / 2:.9g} {h / 2:.9g} {t / 2:.9g}" '
            f'pos="{_fmt9(centre)}" quat="{_fmt9(mat_to_quat(R_tg))}" material="calibration_board" '
            'contype="0" conaffinity="0" group="2" mass="0"/>')
    return asset, geom


def _fmt9(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def _attach_board(body_xml: str, tcp_site: str, geom: str) -> str:
    """Insert ``geom`` in a child body of the TCP site's parent at the site's own frame (its
    ``pos`` / ``quat`` / ``euler`` attributes copied verbatim, so MuJoCo gives both one frame)."""
    m = re.search(rf'<site\s+name="{re.escape(tcp_site)}"([^>]*)/>', body_xml)
    if m is None:
        raise ValueError(f"no <site name={tcp_site!r}> in the robot's body XML to attach the calibration board to")
    frame = " ".join(f'{k}="{v}"' for k, v in re.findall(r'(pos|quat|euler|axisangle|xyaxes|zaxis)="([^"]*)"',
                                                        m.group(1)))
    body = f'<body name="calibration_board" {frame}>{geom}</body>'
    return body_xml[:m.start()] + body + body_xml[m.start():]


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.ravel(v))


def _lookat_quat(pos, target) -> np.ndarray:
    """MuJoCo camera quaternion looking from ``pos`` to ``target`` with world z up."""
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    back = pos - target
    back /= np.linalg.norm(back)  # camera looks along -z
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    return mat_to_quat(np.stack([right, up, back], axis=1))


# Contacts between parts (a leg on or in the tabletop, leg on leg): stiff enough that a peg
# pressed with 100 N onto the tabletop's face or the thread-entry floor sinks well under a
# millimetre (MuJoCo's default, timeconst 0.02 s and impedance 0.9-0.95, let a leg sink 7 mm
# at 30 N and tunnel through the floor at 80 N). A time constant of twice the physics step is
# the stiffest MuJoCo integrates stably. Pads (priority 2) and the world (priority 1) keep
# their own parameters in contacts with parts.

PART_CONTACT = 'solref="0.004 1" solimp="0.995 0.999 0.0005"'


def _tabletop_xml(spec: FurnitureSpec, i: int, mesh_name: str) -> str:
    part = spec.parts[i]
    th = spec.thread
    hx, hy, hz = part.half_extents
    col_base = (
        f'<geom name="{part.name}_col" type="box" size="{_fmt(part.half_extents)}" '
        f'contype="{PART_BIT}" conaffinity="{ROBOT_BIT | PART_BIT | WORLD_BIT}" group="3" '
        f'mass="{part.mass}" friction="{part.friction} 0.005 0.0001" {PART_CONTACT}/>'
    )
    # Peg-only slab around four square holes: split x and z at the hole edges.
    hole_x = sorted({float(c.pose[0, 3]) for c in spec.contacts if c.part == part.name})
    hole_z = sorted({float(c.pose[2, 3]) for c in spec.contacts if c.part == part.name})
    a = th.hole_radius

    def cuts(centers, half):
        edges = [-half]
        for c in centers:
            edges += [c - a, c + a]
        edges.append(half)
        return [(edges[k], edges[k + 1]) for k in range(len(edges) - 1)]

    xs, zs = cuts(hole_x, hx), cuts(hole_z, hz)
    slab = []
    peg_only = (f'contype="0" conaffinity="{PEG_BIT}" group="3" mass="0" friction="{part.friction} 0.005 0.0001" '
                f'{PART_CONTACT}')
    for ix, (x0, x1) in enumerate(xs):
        if ix % 2 == 0:  # a full-length strip between hole columns
            slab.append((0.5 * (x0 + x1), 0.0, 0.5 * (x1 - x0), hz))
        else:
            for iz, (z0, z1) in enumerate(zs):
                if iz % 2 == 0:
                    slab.append((0.5 * (x0 + x1), 0.5 * (z0 + z1), 0.5 * (x1 - x0), 0.5 * (z1 - z0)))
    geoms = [col_base]
    for k, (cx, cz, sx, sz) in enumerate(slab):
        geoms.append(
            f'<geom name="{part.name}_slab{k}" type="box" pos="{cx:.6g} 0 {cz:.6g}" '
            f'size="{sx:.6g} {hy:.6g} {sz:.6g}" {peg_only}/>'
        )
    # Thread-entry floor in each hole: the peg rests on it until the thread catches.
    seat_peg_end = None
    nuts = []
    for j, c in enumerate(spec.contacts):
        if c.part != part.name:
            continue
        x, y_seat, z = (float(v) for v in c.pose[:3, 3])
        # peg end of a seated leg, in the tabletop frame (leg frame y = -peg_end_offset).
        seat_peg_end = y_seat - _peg_end_offset(spec)
        floor_top = seat_peg_end + th.engage_height
        floor_half = 0.5 * (floor_top - (-hy))
        geoms.append(
            f'<geom name="{c.name}_floor" type="box" pos="{x:.6g} {floor_top - floor_half:.6g} {z:.6g}" '
            f'size="{a:.6g} {floor_half:.6g} {a:.6g}" {peg_only}/>'
        )
        mx, my, mz = spec.contact_mouth(j)
        geoms.append(
            f'<site name="{c.name}" pos="{mx:.6g} {my:.6g} {mz:.6g}" quat="1 0 0 0" size="0.004" '
            f'rgba="1 0 0 1" group="4"/>'
        )
        s_max = th.engage_height + 0.004
        # A light nut (lighter than the leg it carries) and no armature: the helical motion's
        # inertia is the leg's own, so a torque on the leg turns the leg, not the tabletop.
        # The hinge is held by a lock (stick) or given a friction loss (slip), rewritten every
        # physics step from the flank load by qdp.sim.thread. The slide's limits bound the
        # thread: seated at 0, the top stop above the point where a leg turned out disengages.
        nuts.append(
            f"""
        <body name="{c.name}_nut" pos="{x:.6g} {y_seat:.6g} {z:.6g}">
          <inertial pos="0 0 0" mass="0.01" diaginertia="4e-6 4e-6 4e-6"/>
          <joint name="{c.name}_turn" type="hinge" axis="0 1 0" limited="false"
                 damping="{THREAD_FRICTION.damping:.6g}" frictionloss="0"
                 solreffriction="0.004 1" solimpfriction="0.99 0.999 0.0001"/>
          <joint name="{c.name}_slide" type="slide" axis="0 1 0" range="0 {s_max:.6g}"
                 damping="0.05" solreflimit="0.004 1" solimplimit="0.99 0.999 0.0001"/>
        </body>"""
        )
    return (
        f'<geom name="{part.name}_visual" type="mesh" mesh="{mesh_name}" contype="0" conaffinity="0" '
        f'group="2" mass="0" material="wood"/>\n' + "\n".join(geoms) + "\n".join(nuts)
    )


def _peg_end_offset(spec: FurnitureSpec) -> float:
    """Distance (m) from a leg's frame origin to its peg end along -y (0.05625 for square_table)."""
    return spec.peg_end_offset


def _leg_xml(spec: FurnitureSpec, i: int, mesh_name: str, variant: str = "nominal") -> str:
    part = spec.parts[i]
    th = spec.thread
    end = _peg_end_offset(spec)
    body_bottom, top = leg_body_span(spec)
    peg_half = 0.5 * th.peg_length
    foot = th.peg_radius / np.sqrt(2.0)  # square inscribed in the peg's end
    hw = part.half_extents[0]
    aff = ROBOT_BIT | PART_BIT | PEG_BIT | WORLD_BIT | ENGAGED_BIT
    col_attr = (f'contype="{PART_BIT}" conaffinity="{aff}" group="3" '
                f'friction="{part.friction} 0.005 0.0001" {PART_CONTACT}')
    if variant == "twisted":
        n = 4  # stacked boxes, each turned by the twist at its mid-height
        h = (top - body_bottom) / n
        cols = []
        for k in range(n):
            a = TWIST_ANGLE * (k + 0.5) / n
            cols.append(
                f'<geom name="{part.name}_col{"" if k == 0 else k}" type="box" '
                f'pos="0 {body_bottom + (k + 0.5) * h:.6g} 0" quat="{np.cos(a / 2):.7f} 0 {np.sin(a / 2):.7f} 0" '
                f'size="{hw} {h / 2:.6g} {hw}" mass="{part.mass * 0.85 / n:.6g}" {col_attr}/>'
            )
        col = "\n".join(cols)
    else:
        body_half = 0.5 * (top - body_bottom)
        col = (f'<geom name="{part.name}_col" type="box" pos="0 {body_bottom + body_half:.6g} 0" '
               f'size="{hw} {body_half:.6g} {hw}" mass="{part.mass * 0.85:.6g}" {col_attr}/>')
    return f"""
      <geom name="{part.name}_visual" type="mesh" mesh="{mesh_name}" contype="0" conaffinity="0" group="2" mass="0" material="leg"/>
      {col}
      <geom name="{part.name}_peg" type="cylinder" pos="0 {-end + peg_half:.6g} 0" quat="0.7071068 -0.7071068 0 0"
            size="{th.peg_radius} {peg_half:.6g}" contype="{PEG_BIT}" conaffinity="{PEG_BIT}"
            group="3" mass="{part.mass * 0.15:.6g}" friction="{part.friction} 0.005 0.0001" {PART_CONTACT}/>
      <geom name="{part.name}_foot" type="box" pos="0 {-end + 0.0005:.6g} 0" size="{foot:.6g} 0.0005 {foot:.6g}"
            contype="{FOOT_BIT}" conaffinity="{WORLD_BIT}" group="3" mass="0" friction="{part.friction} 0.005 0.0001"/>
      <site name="{part.name}_grasp" pos="0 0 0" size="0.004" rgba="0 1 0 1" group="4"/>
      <site name="{part.name}_peg_end" pos="0 {-end:.6g} 0" size="0.003" rgba="0 0 1 1" group="4"/>"""


def build_scene_xml(
    spec: FurnitureSpec,
    robot: RobotSpec,
    *,
    timestep: float = 0.002,
    fixture: FixtureSpec = FixtureSpec(),
    cameras: tuple[CameraSpec, ...] = DEFAULT_CAMERAS,
    shape_variants: dict[str, str] | None = None,
    calibration_board: CalibrationBoard | None = None,
) -> str:
    """MJCF text of the whole scene.

    Args:
        spec: the furniture.
        robot: the arm.
        timestep: physics step, s.
        fixture: the corner fixture.
        cameras: static cameras; a ``wrist`` camera is always added on the hand.
        shape_variants: ``{part name: variant}`` (:mod:`qdp.sim.shapes`), e.g. a twisted leg.
        calibration_board: a board rendered on the hand (:class:`CalibrationBoard`); None (the
            default) leaves the scene as it is.
    """
    variants = dict(shape_variants or {})
    for name, v in variants.items():
        if name not in [p.name for p in spec.parts] or spec.part(name).kind != PartKind.LEG:
            raise ValueError(f"shape variants apply to legs; {name!r} is not a leg of {spec.name}")
    y0, y1 = leg_body_span(spec)
    mesh_assets, part_bodies = [], []
    for i, part in enumerate(spec.parts):
        variant = variants.get(part.name, "nominal")
        mesh_file = variant_mesh(spec.mesh_dir, part.mesh, variant, y0, y1)
        mesh_name = f"{part.name}_mesh"
        mesh_assets.append(f'<mesh name="{mesh_name}" file="{mesh_file}"/>')
        inner = (_tabletop_xml(spec, i, mesh_name) if part.kind == PartKind.TABLETOP
                 else _leg_xml(spec, i, mesh_name, variant))
        part_bodies.append(
            f'<body name="{part.name}" pos="{0.3 + 0.1 * i} -0.5 0.1" quat="0.7071068 0.7071068 0 0">'
            f'<freejoint name="{part.name}_free"/>{inner}</body>'
        )

    # Thread coupling and welds.
    th = spec.thread
    tendons, equalities = [], []
    k = th.pitch / (2 * np.pi)
    for c in spec.contacts:
        # hinge = slide / k, with the hinge as joint1 (the scale then enters the softness right)
        equalities.append(
            f'<joint name="{c.name}_thread" joint1="{c.name}_turn" joint2="{c.name}_slide" '
            f'polycoef="0 {1.0 / k:.8g} 0 0 0" solref="0.004 1" solimp="0.99 0.999 0.0001"/>'
        )
    for c in spec.contacts:
        # stick: hinge held at an angle (polycoef[0], rewritten by qdp.sim.thread)
        equalities.append(
            f'<joint name="{c.name}_lock" joint1="{c.name}_turn" polycoef="0 0 0 0 0" '
            f'solref="0.004 1" solimp="0.99 0.999 0.0001"/>'
        )
    for p in spec.parts:
        if p.name not in spec.attachable:
            continue
        for c in spec.contacts:
            equalities.append(
                f'<weld name="weld_{p.name}_{c.name}" body1="{c.name}_nut" body2="{p.name}" active="false" '
                f'solref="0.004 1" solimp="0.99 0.999 0.0001"/>'
            )

    fx, fy = fixture.corner
    t, h = fixture.thickness, fixture.height
    fix_geoms = (
        f'<geom name="fixture_front" type="box" pos="{fx + t / 2:.6g} {fy - fixture.front_length / 2:.6g} {h / 2:.6g}" '
        f'size="{t / 2:.6g} {fixture.front_length / 2:.6g} {h / 2:.6g}" class="world"/>'
        f'<geom name="fixture_side" type="box" pos="{fx - fixture.side_length / 2 + t:.6g} {fy + t / 2:.6g} {h / 2:.6g}" '
        f'size="{fixture.side_length / 2:.6g} {t / 2:.6g} {h / 2:.6g}" class="world"/>'
    )
    cams = "\n".join(
        f'<camera name="{c.name}" pos="{_fmt(c.pos)}" quat="{_fmt(_lookat_quat(c.pos, c.target))}" fovy="{c.fovy}"/>'
        for c in cameras
    )
    # Wrist camera: on the hand, looking along the approach axis past the fingers.
    tcp_tag = f'<site name="{robot.tcp_site}"'
    if tcp_tag not in robot.body_xml:
        raise ValueError(f"no {tcp_tag}> in the robot's body XML to mount the wrist camera beside")
    body_xml = robot.body_xml.replace(tcp_tag, robot.wrist_camera_xml.replace(
        'name="wrist"', f'name="{WRIST_CAMERA}"') + tcp_tag, 1)
    board_asset = ""
    if calibration_board is not None:
        board_asset, board_geom = _board_xml(calibration_board)
        body_xml = _attach_board(body_xml, robot.tcp_site, board_geom)
    arm_motors = "\n".join(
        f'<motor name="{j}_motor" joint="{j}" ctrllimited="true" ctrlrange="{-lim} {lim}"/>'
        for j, lim in zip(robot.arm_joints, robot.torque_limits)
    )
    fingers = robot.gripper_actuators_xml or "\n".join(
        f'<position name="{j}_servo" joint="{j}" kp="{robot.grip_force_gain}" ctrllimited="true" '
        f'ctrlrange="0 {robot.max_width / 2}" forcelimited="true" forcerange="-20 20"/>'
        for j in robot.finger_joints
    )
    return f"""
<mujoco model="qdp_{spec.name}_{robot.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" cone="elliptic" impratio="10" integrator="implicitfast">
    <flag warmstart="enable"/>
  </option>
  <size memory="20M"/>
  <visual>
    <global offwidth="1280" offheight="960"/>
    <quality shadowsize="2048"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/>
  </visual>
  <default>
    <default class="world">
      <geom contype="{WORLD_BIT}" conaffinity="{PART_BIT | FOOT_BIT}" friction="0.10 0.005 0.0001"
            priority="1" rgba="0.35 0.35 0.40 1"/>
    </default>
    {robot.defaults_xml}
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.82 0.80" rgb2="0.76 0.76 0.74" width="512" height="512"/>
    <material name="tablemat" texture="grid" texrepeat="8 8" reflectance="0"/>
    <material name="wood" rgba="0.86 0.72 0.52 1"/>
    <material name="leg" rgba="0.93 0.88 0.78 1"/>
    {robot.assets_xml}
    {"".join(mesh_assets)}{board_asset}
  </asset>
  <worldbody>
    <light name="key" pos="0.4 -0.3 1.6" dir="0 0.15 -1" diffuse="0.7 0.7 0.7" castshadow="true"/>
    <light name="fill" pos="1.2 0.8 1.2" dir="-0.6 -0.5 -0.6" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <geom name="worktable" type="plane" size="0.9 0.9 0.01" pos="0.4 0 0" class="world" material="tablemat"/>
    {fix_geoms}
    {cams}
    {body_xml}
    {"".join(part_bodies)}
  </worldbody>
  <tendon>{"".join(tendons)}</tendon>
  <equality>{"".join(equalities)}{robot.equality_xml}</equality>
  <actuator>
    {arm_motors}
    {fingers}
  </actuator>
</mujoco>
"""
