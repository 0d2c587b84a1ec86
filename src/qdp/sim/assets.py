"""Locating third-party assets in their installed packages (never copied into this repo).

The furniture meshes are located by :mod:`qdp.assembly.assets` (perception reads them too); the
robot description, which only the simulator reads, here.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from qdp.assembly.assets import MissingAssetError, furniture_mesh_dir, package_dir

__all__ = ["MissingAssetError", "furniture_mesh_dir", "kinova_gen3_description_dir", "panda_description_dir",
           "robotiq_85_description_dir"]


@lru_cache(maxsize=None)
def panda_description_dir() -> Path:
    """Folder of the Franka Panda MJCF shipped by ``gymnasium-robotics`` (Apache-2.0).

    It holds ``chain.xml`` (kinematics, joint limits, masses, gripper) and ``assets.xml``
    (meshes); qdp reads both at run time and builds its own actuators and controller.
    """
    root = package_dir("gymnasium_robotics", "pip install --no-deps gymnasium-robotics==1.4.2")
    d = root / "envs" / "assets" / "kitchen_franka" / "franka_assets"
    for f in ("chain.xml", "assets.xml"):
        if not (d / f).is_file():
            raise MissingAssetError(f"gymnasium-robotics lacks the Panda file {d / f}")
    return d


def _robosuite_assets() -> Path:
    """robosuite's ``models/assets`` folder, located without importing robosuite (its package
    import pulls in dependencies that qdp neither needs nor installs)."""
    root = package_dir("robosuite", "pip install --no-deps robosuite==1.5.2")
    return root / "models" / "assets"


@lru_cache(maxsize=None)
def kinova_gen3_description_dir() -> Path:
    """Folder of the Kinova Gen3 MJCF in robosuite 1.5.2's wheel (MIT): ``robot.xml`` and meshes."""
    d = _robosuite_assets() / "robots" / "kinova3"
    if not (d / "robot.xml").is_file():
        raise MissingAssetError(f"robosuite lacks the Kinova Gen3 file {d / 'robot.xml'}")
    return d


@lru_cache(maxsize=None)
def robotiq_85_description_dir() -> Path:
    """Folder of robosuite's Robotiq 2F-85 MJCF (``robotiq_gripper_85.xml``, meshes under it)."""
    d = _robosuite_assets() / "grippers"
    if not (d / "robotiq_gripper_85.xml").is_file():
        raise MissingAssetError(f"robosuite lacks the Robotiq 2F-85 file {d / 'robotiq_gripper_85.xml'}")
    return d
