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
from typing import Callable

import numpy as np

from qdp.sim.assets import panda_description_dir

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
        grip_force_gain: finger position-servo gain, N/m.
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


ROBOTS: dict[str, Callable[[], RobotSpec]] = {"panda": _panda}


def get_robot(name: str) -> RobotSpec:
    """Robot spec by name; an unknown name raises with the list of known robots."""
    try:
        factory = ROBOTS[name]
    except KeyError:
        raise ValueError(f"unknown robot {name!r}; choose one of {sorted(ROBOTS)}") from None
    return factory()
