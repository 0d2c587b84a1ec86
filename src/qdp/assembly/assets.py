"""Locating third-party assets in their installed packages (never copied into this repo).

The furniture meshes live here, below both the simulator (which renders them) and perception
(which samples them); the robot's description is located by :mod:`qdp.sim.assets`.
"""

from __future__ import annotations

import importlib.util
from functools import lru_cache
from pathlib import Path


class MissingAssetError(RuntimeError):
    """A third-party asset package is not installed or lacks the expected file."""


def package_dir(package: str, install_hint: str) -> Path:
    """Folder of an installed package, or :class:`MissingAssetError` naming the install command."""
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
    root = package_dir("furniture_bench", "pip install --no-deps furniture-bench==0.1")
    d = root / "assets" / "furniture" / "mesh" / furniture
    if not d.is_dir():
        raise MissingAssetError(f"furniture-bench has no meshes for {furniture!r} (looked in {d})")
    return d
