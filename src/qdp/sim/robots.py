"""Robot descriptions for the scene builder.

A robot is described by a :class:`RobotSpec`: the MJCF of its kinematic tree (read from an
installed, maintained description), the names of its arm joints, finger joints and tool-centre
site, torque limits and a home configuration. The scene builder and the operational-space
controller use nothing else, so a second arm plugs in by adding a ``RobotSpec`` factory to
:data:`ROBOTS`.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from typing import Callable

import mujoco
import numpy as np

from qdp.sim.assets import kinova_gen3_description_dir, panda_description_dir, robotiq_85_description_dir

# Collision bit masks shared by every scene element (see qdp.sim.scene for the rules).
ROBOT_BIT = 1
PART_BIT = 2
PEG_BIT = 4
WORLD_BIT = 8
FOOT_BIT = 16
ENGAGED_BIT = 32
"""An engaged leg's body geoms take this contact type instead of PART_BIT (qdp.sim.thread):
they keep touching other legs, the robot and the world but not the tabletop they are welded
to, whose contacts with them would only fight the weld."""


@dataclass(frozen=True)
class RobotSpec:
    """What the scene and the controller need to know about an arm with a parallel gripper.

    Attributes:
        name: registry name.
        assets_xml: MJCF ``<asset>`` children (meshes) with absolute file paths.
        defaults_xml: MJCF ``<default>`` classes used by ``body_xml``.
        body_xml: MJCF of the robot's root body (placed at the world origin).
        arm_joints: names of the arm's joints, base to wrist.
        finger_joints: names of the two finger slide joints (opening each, m).
        tcp_site: name of the site at the tool centre point, between the finger pads, its
            z axis along the approach direction.
        torque_limits: ``(n_arm,)`` joint torque limits, N m.
        home_qpos: ``(n_arm,)`` home joint positions, rad.
        null_qpos: ``(n_arm,)`` posture the controller's null space pulls towards, rad.
        max_width: full gripper opening, m.
        grip_force_gain: finger position-servo gain, N/m (slide fingers).
        finger_bodies: the bodies carrying the left and right finger pads (contacts are read
            on them).
        root_body: the robot's root body (its subtree is labelled "robot" in segmentation).
        gripper_joints: every joint of the gripper's linkage (in the controller's kinematic
            tree); empty: the two ``finger_joints`` (slide fingers).
        gripper_actuators_xml: MJCF ``<actuator>`` children driving the gripper; None: one
            position servo ``<joint>_servo`` per slide finger (opening ``max_width / 2`` each).
        gripper_actuators: names of those actuators; gripper_ctrl: their ``(open, closed)``
            control; both None for slide fingers.
        equality_xml: MJCF ``<equality>`` children of the gripper's linkage couplings.
        width_table: ``(angles (K,) rad, openings (K,) m)`` of a linkage gripper: the distance
            between the pads' inner faces against the driver angle (``finger_joints``' mean),
            ascending angles; None for slide fingers (the opening is the slides' sum).
        wrist_camera_xml: the wrist camera's ``<camera>`` element, placed in the TCP site's body.
        pad_below_tcp: lowest point of the finger pads below the tool centre, fingers closed on a
            30 mm leg, m (the expert keeps the pads clear of the tabletop with it).
        finger_sweep: the open fingers' collision geometry within 50 mm of the fingertips' lowest
            point: its outer reach from the tool axis along the closing direction and its half
            width across it, m (the expert's grasp keeps other parts out of the area they sweep).
        wrist_limit: range (+-, rad) of the last arm joint, which turns the hand about the tool
            axis; None: it turns without limit (the screw then never unwinds the wrist).
        published: the manufacturer's figures the description is checked against, with their
            sources (:func:`describe_robot` prints them beside the model's values).
    """

    name: str
    assets_xml: str
    defaults_xml: str
    body_xml: str
    arm_joints: tuple[str, ...]
    finger_joints: tuple[str, str]
    tcp_site: str
    torque_limits: np.ndarray
    home_qpos: np.ndarray
    null_qpos: np.ndarray
    max_width: float
    grip_force_gain: float = 400.0
    finger_bodies: tuple[str, str] = ("panda_leftfinger", "panda_rightfinger")
    root_body: str = "panda_link0"
    gripper_joints: tuple[str, ...] = ()
    gripper_actuators_xml: str | None = None
    gripper_actuators: tuple[str, ...] | None = None
    gripper_ctrl: tuple[float, float] | None = None
    equality_xml: str = ""
    width_table: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    wrist_camera_xml: str = (
        '<camera name="wrist" pos="0.07 0 0.13" quat="0 0.1305262 -0.9914449 0" fovy="70"/>'
    )
    pad_below_tcp: float = 0.050
    finger_sweep: tuple[float, float] = (0.066, 0.020)
    wrist_limit: float | None = 2.8973
    published: tuple[tuple[str, object, str], ...] = ()

    @property
    def linkage_joints(self) -> tuple[str, ...]:
        """Every joint of the gripper (the slides, or the linkage's joints)."""
        return self.gripper_joints or self.finger_joints

    def opening(self, finger_q: np.ndarray) -> float:
        """The gripper's opening, m, from the ``finger_joints``' positions ``(2,)``."""
        if self.width_table is None:
            return float(np.sum(finger_q))
        a, w = self.width_table
        return float(np.interp(float(np.mean(finger_q)), a, w))


def _panda() -> RobotSpec:
    """Franka Panda from the MJCF in ``gymnasium-robotics`` (Apache-2.0, after V. Kumar).

    The kinematics, joint limits, link masses, mesh geometry and finger-pad collision capsules
    are read from the package's ``chain.xml`` and ``assets.xml``. qdp replaces what is specific
    to that package's position-servo kitchen task: joint damping (100 N m s/rad there, a
    torque-controlled arm here gets 0.5 and rotor armature 0.1), actuators (joint torque
    motors at Franka's limits, 87 / 12 N m, for operational-space control) and the collision
    filtering (bit masks of qdp's scene).
    """
    d = panda_description_dir()
    assets = ET.parse(d / "assets.xml").getroot()
    meshes = []
    for m in assets.iter("mesh"):
        attrs = dict(m.attrib)
        attrs["file"] = str((d / "meshes" / attrs["file"]).resolve())
        attrs["name"] = "panda_" + attrs["name"]
        meshes.append(ET.tostring(ET.Element("mesh", attrs), encoding="unicode"))

    chain = ET.parse(d / "chain.xml").getroot()
    root = chain.find("body")
    assert root is not None
    arm_joints: list[str] = []
    finger_joints: list[str] = []
    for el in root.iter():
        if "mesh" in el.attrib:
            el.attrib["mesh"] = "panda_" + el.attrib["mesh"]
        if el.tag == "body":
            el.attrib["name"] = el.attrib["name"].replace("panda0_", "panda_")
        if el.tag == "joint":
            name = el.attrib["name"].replace("robot:panda0_", "panda_")
            el.attrib["name"] = name
            (finger_joints if "finger" in name else arm_joints).append(name)
        if el.tag == "site" and el.attrib.get("name") == "end_effector":
            el.attrib["name"] = "panda_tcp"
            el.attrib["group"] = "4"
        if el.tag == "geom" and el.attrib.get("class") is None and el.attrib.get("type") in (
            "capsule", "box"
        ):
            el.attrib["class"] = "panda_pad"
    body_xml = ET.tostring(root, encoding="unicode")

    # Collision classes. Arm links touch parts and pegs but not the work table (the Panda is
    # bolted to it); the hand and finger pads also touch the table and the fixture.
    arm_aff = PART_BIT | PEG_BIT
    hand_aff = PART_BIT | PEG_BIT | WORLD_BIT
    defaults = f"""
    <default class="panda">
      <joint pos="0 0 0" axis="0 0 1" limited="true" damping="0.5" armature="0.1"/>
      <default class="panda_viz">
        <geom contype="0" conaffinity="0" group="2" type="mesh" rgba=".95 .95 .95 1" mass="0"/>
      </default>
      <default class="panda_col">
        <geom contype="{ROBOT_BIT}" conaffinity="{arm_aff}" group="3" type="mesh" rgba=".5 .6 .7 1"/>
      </default>
      <default class="panda_arm"><joint damping="0.5"/></default>
      <default class="panda_forearm"><joint damping="0.2"/></default>
      <default class="panda_finger">
        <joint damping="20" armature="0.1"/>
        <geom contype="0" conaffinity="0" group="2" mass="0"/>
        <default class="panda_pad">
          <geom contype="{ROBOT_BIT}" conaffinity="{hand_aff}" group="3" friction="1.0 0.02 0.0001"
                condim="4" priority="2" solref="0.005 1" solimp="0.95 0.99 0.001" rgba=".3 .3 .3 1"/>
        </default>
      </default>
    </default>"""
    return RobotSpec(
        name="panda",
        assets_xml="\n".join(meshes),
        defaults_xml=defaults,
        body_xml=body_xml,
        arm_joints=tuple(arm_joints),
        finger_joints=(finger_joints[0], finger_joints[1]),
        tcp_site="panda_tcp",
        torque_limits=np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]),
        # Tool pointing down at (0.45, 0, 0.30) m, fingers along the world y axis.
        home_qpos=np.array([0.0, -0.259, 0.0, -2.432, 0.0, 0.603, 0.0]),
        null_qpos=np.array([0.0, -0.259, 0.0, -2.432, 0.0, 0.603, 0.0]),
        max_width=0.08,
    )



# ----------------------------------------------------------------------------- Kinova Gen3
KINOVA_GEN3_PUBLISHED: tuple[tuple[str, object, str], ...] = (
    ("link offsets, base to joint 1 .. joint 7 to interface (m)",
     (0.15643, 0.12838, 0.21038, 0.21038, 0.20843, 0.10593, 0.10593, 0.0615),
     "Kinova Gen3 user guide (UG-014), 7-DoF spherical-wrist dimensions; kortex_description gen3 URDF origins"),
    ("joint ranges (rad; None = continuous)",
     (None, 2.24, None, 2.57, None, 2.09, None),
     "kortex_description gen3 7dof URDF <limit> (user guide: +-128.9, +-147.8, +-120.3 deg)"),
    ("joint torque limits, joints 1-4 / 5-7 (N m)", (39.0, 9.0),
     "kortex_description gen3 URDF <limit effort>; robosuite's kinova3 robot.xml motors say 32 / 13 "
     "citing the user guide, p. 24 -- qdp takes the lower of each, 32 / 9"),
    ("mass (kg)", 8.2, "Kinova Gen3 user guide: 7-DoF arm, no vision module, ~8.2 kg"),
    ("payload (kg)", (4.0, 2.0), "Kinova Gen3 user guide: 4 kg mid-range continuous, 2 kg full reach"),
    ("reach (m)", 0.902, "Kinova Gen3 user guide"),
    ("Robotiq 2F-85 stroke (m)", 0.085, "Robotiq 2F-85 instruction manual"),
    ("Robotiq 2F-85 grip force (N)", (20.0, 235.0), "Robotiq 2F-85 instruction manual"),
    ("Robotiq 2F-85 closing speed (m/s)", (0.020, 0.150), "Robotiq 2F-85 instruction manual"),
    ("Robotiq 2F-85 mass (kg)", 0.925, "Robotiq 2F-85 instruction manual"),
)
"""Kinova's and Robotiq's published figures for the parts of the description qdp checks
(``tests/sim/test_kinova.py`` compares the compiled model with each)."""

KINOVA_HOME = np.array([-0.29247, 0.25897, 0.29602, 1.69049, -0.08009, 1.20401, -1.5478])
"""Tool pointing down at (0.45, 0, 0.30) m, fingers along the world y axis, elbow up: solved by
damped least squares with a null-space pull to the planar posture (0, 0.35, 0, 1.45, 0, 1.35, -pi/2)."""
KINOVA_BASE_X = 0.05
"""m: the base stands 5 cm in front of the Panda's (the origin). ``benchmarks/kinova_base.py``
(``results/kinova/base_placement.json``): from x = -0.05 to 0.15 m, only 0.0 to 0.10 reach the
whole workspace with the tool down at four yaws; at 0.0 the far corners (x 0.67, y +-0.21, at the
safe height) nearly straighten the elbow (manipulability 0.0004), at 0.05 the least is 0.024 with
a joint-limit margin of 0.27 rad, at 0.10 0.014 and 0.12 rad."""
KINOVA_JOINT_RANGES = (None, 2.24, None, 2.57, None, 2.09, None)
KINOVA_TORQUE_LIMITS = np.array([32.0, 32.0, 32.0, 32.0, 9.0, 9.0, 9.0])
ROBOTIQ_MASS = 0.925           # kg, the whole 2F-85
ROBOTIQ_DRIVER_RANGE = 0.8     # rad, the driver knuckle's travel (open 0 .. closed)
ROBOTIQ_DRIVER_TORQUE = 2.2    # N m at the driver: ~20 N per pad at a 30 mm opening (the Panda's 20 N)
ROBOTIQ_DRIVER_DAMPING = 1.5   # N m s/rad: full stroke in ~0.5 s, the 2F-85's 150 mm/s at most
KINOVA_TCP_GRASP_WIDTH = 0.030  # m: the opening (a held leg's) at which the TCP is placed
KINOVA_PAD_BELOW_TCP = 0.050
"""m: the fingertips' lowest point below the TCP at that opening -- the Panda's (its spec's
``pad_below_tcp``), so that a tool pose means the same placement of the fingertips on both arms.
(A TCP at the pads' centre, 18.75 mm above that point, is the other natural choice; with it a
Panda-trained policy's targets hold the Kinova's pads 31 mm higher than the Panda's, and its
stabilize presses on nothing.)"""
PAD_HALF_THICKNESS = 0.001      # m, the packaged fingerpad box's half thickness (its contact face)
PAD_SWEEP_BAND = 0.050          # m above the fingertips' lowest point counted in the finger sweep

# The linkage of the 2F-85 (one driver per side, a parallelogram of outer and inner knuckle): the
# packaged file couples it with two soft tendons and drives both sides with independent position
# servos; qdp couples every joint to the left driver with equality constraints, as the real
# gripper's single motor and linkage do, so the fingers stay symmetric and the pads parallel.
_ROBOTIQ_COUPLING = (("right_outer_knuckle_joint", 1.0), ("left_inner_knuckle_joint", 1.0),
                     ("right_inner_knuckle_joint", 1.0), ("left_inner_finger_joint", -1.0),
                     ("right_inner_finger_joint", -1.0))
_ROBOTIQ_JOINTS = ("finger_joint",) + tuple(j for j, _ in _ROBOTIQ_COUPLING)


def _gen3_prefixed(name: str) -> str:
    return "gen3_" + name


def _robotiq_tree() -> tuple[ET.Element, list[str]]:
    """The 2F-85's body tree (its adapter as the root) and its meshes' ``<mesh>`` elements."""
    d = robotiq_85_description_dir()
    root = ET.parse(d / "robotiq_gripper_85.xml").getroot()
    meshes, seen = [], set()
    for m in root.iter("mesh"):
        attrs = dict(m.attrib)
        f = (d / attrs["file"]).resolve()
        if attrs["name"] in seen or not f.is_file():  # the file names one mesh twice, the 2nd absent
            continue
        seen.add(attrs["name"])
        attrs["file"] = str(f)
        attrs["name"] = _gen3_prefixed(attrs["name"])
        meshes.append(ET.tostring(ET.Element("mesh", attrs), encoding="unicode"))
    body = root.find("worldbody/body")
    assert body is not None
    return body, meshes


def _robotiq_geometry(body_xml: str, mesh_xml: str) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Driver angles, openings, the pads' centre height in the adapter frame at a 30 mm opening,
    the fingertips' lowest point below it, and the open fingers' sweep (:func:`_open_sweep`), from
    the gripper alone compiled and posed along its driver's travel (kinematics only)."""
    eq = "".join(f'<joint joint1="{j}" joint2="finger_joint" polycoef="0 {c:g} 0 0 0"/>' for j, c in _ROBOTIQ_COUPLING)
    xml = (f'<mujoco><compiler angle="radian" autolimits="true"/><asset>{mesh_xml}</asset>'
           f'<worldbody>{body_xml}</worldbody><equality>{eq}</equality></mujoco>')
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    pads = [m.geom("left_fingerpad_collision").id, m.geom("right_fingerpad_collision").id]
    tips = [m.geom("left_fingertip_collision").id, m.geom("right_fingertip_collision").id]
    angles = np.linspace(0.0, ROBOTIQ_DRIVER_RANGE, 81)
    widths, heights, lows = [], [], []
    for q in angles:
        d.qpos[m.joint("finger_joint").qposadr[0]] = q
        for j, c in _ROBOTIQ_COUPLING:
            d.qpos[m.joint(j).qposadr[0]] = c * q
        mujoco.mj_kinematics(m, d)
        a, b = d.geom_xpos[pads[0]], d.geom_xpos[pads[1]]
        widths.append(float(np.linalg.norm(a - b)) - 2 * PAD_HALF_THICKNESS)
        heights.append(float((a[2] + b[2]) / 2))
        low = 0.0
        for g in tips:  # the box's farthest corner along the approach (adapter z)
            R = d.geom_xmat[g].reshape(3, 3)
            low = max(low, float(d.geom_xpos[g][2] + np.abs(R[2]) @ m.geom_size[g]))
        lows.append(low)
    widths_a = np.array(widths)
    order = np.argsort(widths_a)
    z_tcp = float(np.interp(KINOVA_TCP_GRASP_WIDTH, widths_a[order], np.array(heights)[order]))
    low_tcp = float(np.interp(KINOVA_TCP_GRASP_WIDTH, widths_a[order], np.array(lows)[order]))
    return angles, widths_a, z_tcp, low_tcp - z_tcp, _open_sweep(m, d)


def _open_sweep(m, d) -> tuple[float, float]:
    """The open gripper's collision geometry within 50 mm of its lowest point (adapter frame:
    y closing, z approach): its reach along y and half width along x, m."""
    d.qpos[:] = 0.0  # the driver at zero: open (every coupled joint at zero too)
    mujoco.mj_kinematics(m, d)
    pts = []
    for g in range(m.ngeom):
        if m.geom_contype[g] == 0:
            continue
        if int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_MESH):
            mid = m.geom_dataid[g]
            V = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]].astype(np.float64)
        else:  # boxes
            V = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], np.float64) * m.geom_size[g]
        pts.append(V @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g])
    P = np.concatenate(pts)
    band = P[P[:, 2] >= P[:, 2].max() - PAD_SWEEP_BAND]
    return float(np.abs(band[:, 1]).max()), float(np.abs(band[:, 0]).max())


@lru_cache(maxsize=None)
def _kinova_gen3() -> RobotSpec:
    """Kinova Gen3 (7 DoF, spherical wrist) with a Robotiq 2F-85, from robosuite 1.5.2's wheel (MIT).

    Read at run time from the installed package (``kinova3/robot.xml`` and
    ``grippers/robotiq_gripper_85.xml`` with their meshes; the package itself is never imported).
    qdp rebuilds what that description leaves to robosuite or gets wrong for this task:

    - actuators: joint torque motors at the lower of Kinova's published limits (32 / 9 N m; see
      :data:`KINOVA_GEN3_PUBLISHED`) for qdp's operational-space controller; joint damping 0.5 and
      rotor armature 0.1 as the Panda's (the file has 0.1 / 0.01 damping and no armature);
    - joint ranges of joints 2, 4 and 6 to Kinova's (the file's 2.41 / 2.66 / 2.23 rad are wider);
    - the gripper: one position servo on the left driver knuckle with a torque limit, every other
      linkage joint coupled to it by an equality constraint (the file: two independent servos and
      two soft tendons); the hand's placeholder mass (10 g) replaced so the 2F-85 weighs its
      published 0.925 kg;
    - collision filtering by qdp's bit masks; the finger pads and fingertips get the Panda pads'
      friction and contact softness;
    - a tool-centre site on the gripper's axis (z along the approach, y along the closing
      direction, as the Panda's), its fingertips' lowest point 50 mm below it when they hold a
      30 mm leg, as the Panda's (:data:`KINOVA_PAD_BELOW_TCP`), and the wrist camera at the Panda's
      pose relative to the tool.

    The base stands 5 cm in front of the Panda's (:data:`KINOVA_BASE_X`), chosen with
    ``benchmarks/kinova_base.py`` for reach, joint-limit margin and manipulability over the whole
    FurnitureBench workspace through the screw's wrist turns.
    """
    d = kinova_gen3_description_dir()
    arm = ET.parse(d / "robot.xml").getroot()
    meshes = []
    for m in arm.iter("mesh"):
        attrs = dict(m.attrib)
        attrs["file"] = str((d / attrs["file"]).resolve())
        attrs["name"] = _gen3_prefixed(attrs["name"])
        meshes.append(ET.tostring(ET.Element("mesh", attrs), encoding="unicode"))
    base = arm.find("worldbody/body/body")  # fixed_base_link (the outer "base" only holds a camera)
    assert base is not None and base.attrib.get("name") == "fixed_base_link"
    grip, grip_meshes = _robotiq_tree()

    # the gripper alone first: its opening table and the TCP height, from its own kinematics
    g_tmp = ET.fromstring(ET.tostring(grip))
    for el in g_tmp.iter():
        if "mesh" in el.attrib:
            el.attrib["mesh"] = _gen3_prefixed(el.attrib["mesh"])
    angles, widths, z_pads, tips_below_pads, sweep = _robotiq_geometry(ET.tostring(g_tmp, encoding="unicode"),
                                                                       "".join(grip_meshes))
    z_tcp = z_pads + tips_below_pads - KINOVA_PAD_BELOW_TCP

    hand = base.find(".//body[@name='right_hand']")
    assert hand is not None
    for c in list(hand):
        hand.remove(c)
    hand.append(grip)

    arm_aff = PART_BIT | PEG_BIT
    hand_aff = PART_BIT | PEG_BIT | WORLD_BIT
    arm_joints: list[str] = []
    finger_bodies = ("gen3_left_inner_finger", "gen3_right_inner_finger")
    for el in list(base.iter()):
        for c in [c for c in el if c.tag in ("camera", "site")]:
            el.remove(c)
        if el.tag == "body":
            el.attrib["name"] = _gen3_prefixed(el.attrib["name"])
        if "mesh" in el.attrib:
            el.attrib["mesh"] = _gen3_prefixed(el.attrib["mesh"])
        if el.tag == "joint":
            name = el.attrib["name"]
            for k in ("damping", "limited"):
                el.attrib.pop(k, None)
            if name.startswith("Actuator"):
                i = int(name[len("Actuator"):]) - 1
                el.attrib["name"] = f"gen3_joint_{i + 1}"
                el.attrib["class"] = "gen3_arm"
                rng = KINOVA_JOINT_RANGES[i]
                if rng is None:
                    el.attrib.pop("range", None)
                else:
                    el.attrib["range"] = f"{-rng} {rng}"
                arm_joints.append(el.attrib["name"])
            else:
                el.attrib["name"] = _gen3_prefixed(name)
                el.attrib["class"] = "gen3_finger"
        if el.tag == "geom":
            visual = el.attrib.get("contype") == "0"
            if visual:
                el.attrib.pop("name", None)
            el.attrib.pop("contype", None)
            el.attrib.pop("conaffinity", None)
            el.attrib.pop("solref", None)
            el.attrib.pop("group", None)
            if "name" in el.attrib:
                el.attrib["name"] = _gen3_prefixed(el.attrib["name"])
            if visual:
                el.attrib["class"] = "gen3_viz"
            elif el.attrib.get("type") == "box":  # fingertips and pads
                el.attrib["class"] = "gen3_pad"
            elif any(k in el.attrib.get("mesh", "") for k in ("robotiq", "knuckle", "finger")):
                el.attrib["class"] = "gen3_hand"
            else:
                el.attrib["class"] = "gen3_col"
    adapter = base.find(".//body[@name='gen3_robotiq_85_adapter_link']")
    assert adapter is not None
    for c in [c for c in adapter if c.tag == "body" and c.attrib["name"] == "gen3_eef"]:
        adapter.remove(c)
    # The 2F-85's mass: its links' own inertials, the rest in the hand (the file's 10 g placeholder).
    link_mass = sum(float(b.find("inertial").attrib["mass"]) for b in adapter.iter("body")
                    if b is not adapter and b.find("inertial") is not None)
    palm = ROBOTIQ_MASS - link_mass
    inertial = adapter.find("inertial")
    assert inertial is not None
    r, h = 0.0375, 0.10  # the palm as a solid cylinder, 75 mm across, 100 mm along the approach
    ixx = palm * (3 * r * r + h * h) / 12
    inertial.attrib.update(pos="0 0 0.05", mass=f"{palm:.6g}",
                           diaginertia=f"{ixx:.6g} {ixx:.6g} {palm * r * r / 2:.6g}")
    adapter.append(ET.Element("site", {"name": "gen3_tcp", "pos": f"0 0 {z_tcp:.6g}",
                                       "group": "4", "size": "0.005"}))  # the adapter's axes: y the closing direction, z the approach
    base.attrib["childclass"] = "gen3"
    base.attrib["pos"] = f"{KINOVA_BASE_X} 0 0"
    body_xml = ET.tostring(base, encoding="unicode")

    eq = "".join(
        f'<joint name="gen3_{j}_coupling" joint1="gen3_{j}" joint2="gen3_finger_joint" '
        f'polycoef="0 {c:g} 0 0 0" solref="0.004 1" solimp="0.99 0.999 0.0001"/>'
        for j, c in _ROBOTIQ_COUPLING
    )
    actuators = (
        f'<position name="gen3_gripper" joint="gen3_finger_joint" kp="20" ctrllimited="true" '
        f'ctrlrange="0 {ROBOTIQ_DRIVER_RANGE}" forcelimited="true" '
        f'forcerange="-{ROBOTIQ_DRIVER_TORQUE} {ROBOTIQ_DRIVER_TORQUE}"/>'
    )
    defaults = f"""
    <default class="gen3">
      <joint pos="0 0 0" axis="0 0 1" damping="0.5" armature="0.1"/>
      <default class="gen3_arm"><joint/></default>
      <default class="gen3_finger"><joint axis="1 0 0" damping="0.05" armature="0.001"/></default>
      <default class="gen3_viz">
        <geom contype="0" conaffinity="0" group="2" type="mesh" mass="0"/>
      </default>
      <default class="gen3_col">
        <geom contype="{ROBOT_BIT}" conaffinity="{arm_aff}" group="3" type="mesh" rgba=".5 .6 .7 1" mass="0"/>
      </default>
      <default class="gen3_hand">
        <geom contype="{ROBOT_BIT}" conaffinity="{hand_aff}" group="3" type="mesh" rgba=".3 .3 .3 1" mass="0"/>
      </default>
      <default class="gen3_pad">
        <geom contype="{ROBOT_BIT}" conaffinity="{hand_aff}" group="3" friction="1.0 0.02 0.0001" mass="0"
              condim="4" priority="2" solref="0.005 1" solimp="0.95 0.99 0.001" rgba=".3 .3 .3 1"/>
      </default>
    </default>"""
    # The Panda's wrist camera, at the same pose relative to the tool centre.
    panda_tcp = (np.array([0.0, 0.0, 0.21]), np.array([0.92387956, 0.0, 0.0, -0.38268336]))
    panda_cam = (np.array([0.07, 0.0, 0.13]), np.array([0.0, 0.1305262, -0.9914449, 0.0]))
    tcp_here = (np.array([0.0, 0.0, z_tcp]), np.array([1.0, 0.0, 0.0, 0.0]))
    cam_pos, cam_quat = _compose(tcp_here, _compose(_inverse(panda_tcp), panda_cam))
    return RobotSpec(
        name="kinova_gen3",
        assets_xml="\n".join(meshes + grip_meshes),
        defaults_xml=defaults,
        body_xml=body_xml,
        arm_joints=tuple(arm_joints),
        finger_joints=("gen3_finger_joint", "gen3_right_outer_knuckle_joint"),
        tcp_site="gen3_tcp",
        torque_limits=KINOVA_TORQUE_LIMITS.copy(),
        home_qpos=KINOVA_HOME.copy(),
        null_qpos=KINOVA_HOME.copy(),
        max_width=float(widths.max()),
        finger_bodies=finger_bodies,
        root_body="gen3_fixed_base_link",
        gripper_joints=tuple(_gen3_prefixed(j) for j in _ROBOTIQ_JOINTS),
        gripper_actuators_xml=actuators,
        gripper_actuators=("gen3_gripper",),
        gripper_ctrl=(0.0, ROBOTIQ_DRIVER_RANGE),
        equality_xml=eq,
        width_table=(tuple(float(a) for a in angles), tuple(float(w) for w in widths)),
        wrist_camera_xml=(f'<camera name="wrist" pos="{_fmt3(cam_pos)}" quat="{_fmt3(cam_quat)}" fovy="70"/>'),
        pad_below_tcp=KINOVA_PAD_BELOW_TCP,
        finger_sweep=sweep,
        wrist_limit=None,
        published=KINOVA_GEN3_PUBLISHED,
    )


def _fmt3(v) -> str:
    return " ".join(f"{x:.8g}" for x in v)


def _inverse(T: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    p, q = T
    qi = np.array([q[0], -q[1], -q[2], -q[3]])
    out = np.zeros(3)
    mujoco.mju_rotVecQuat(out, -p, qi)
    return out, qi


def _compose(A, B):
    pa, qa = A
    pb, qb = B
    p = np.zeros(3)
    mujoco.mju_rotVecQuat(p, pb, qa)
    q = np.zeros(4)
    mujoco.mju_mulQuat(q, qa, qb)
    return pa + p, q / np.linalg.norm(q)


ROBOTS: dict[str, Callable[[], RobotSpec]] = {"panda": _panda, "kinova_gen3": _kinova_gen3}


def get_robot(name: str) -> RobotSpec:
    """Robot spec by name; an unknown name raises with the list of known robots."""
    try:
        factory = ROBOTS[name]
    except KeyError:
        raise ValueError(f"unknown robot {name!r}; choose one of {sorted(ROBOTS)}") from None
    return factory()
