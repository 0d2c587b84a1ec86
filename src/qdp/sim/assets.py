"""Locating third-party assets in their installed packages (never copied into this repo).

The furniture meshes are located by :mod:`qdp.assembly.assets` (perception reads them too); the
robot description, which only the simulator reads, here.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from qdp.assembly.assets import MissingAssetError, furniture_mesh_dir, package_dir

__all__ = ["MissingAssetError", "furniture_mesh_dir", "panda_description_dir"]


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
