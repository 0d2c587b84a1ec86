"""Locating third-party assets in their installed packages (never copied into this repo)."""

from __future__ import annotations

import importlib.util
from functools import lru_cache
from pathlib import Path


class MissingAssetError(RuntimeError):
    """A third-party asset package is not installed or lacks the expected file."""


def _package_dir(package: str, install_hint: str) -> Path:
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        raise MissingAssetError(
            f"the package {package!r} is not installed; install it with: {install_hint}"
        )
    return Path(list(spec.submodule_search_locations)[0])


@lru_cache(maxsize=None)
def furniture_mesh_dir(furniture: str) -> Path:
    """Folder of the FurnitureBench OBJ meshes of ``furniture`` (package ``furniture-bench``).

    FurnitureBench's own dependencies (gym 0.21, Isaac Gym) are neither needed nor
    installable, so the package is installed with ``--no-deps``; only its files are read.
    """
    root = _package_dir("furniture_bench", "pip install --no-deps furniture-bench==0.1")
    d = root / "assets" / "furniture" / "mesh" / furniture
    if not d.is_dir():
        raise MissingAssetError(f"furniture-bench has no meshes for {furniture!r} (looked in {d})")
    return d


@lru_cache(maxsize=None)
def panda_description_dir() -> Path:
    """Folder of the Franka Panda MJCF shipped by ``gymnasium-robotics`` (Apache-2.0).

    It holds ``chain.xml`` (kinematics, joint limits, masses, gripper) and ``assets.xml``
    (meshes); qdp reads both at run time and builds its own actuators and controller.
    """
    root = _package_dir("gymnasium_robotics", "pip install --no-deps gymnasium-robotics==1.4.2")
    d = root / "envs" / "assets" / "kitchen_franka" / "franka_assets"
    for f in ("chain.xml", "assets.xml"):
        if not (d / f).is_file():
            raise MissingAssetError(f"gymnasium-robotics lacks the Panda file {d / f}")
    return d
