"""The folder of derived, rebuildable files (sampled clouds, twisted meshes, surface grids)."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """Folder for derived assets: ``$QDP_CACHE`` or ``~/.cache/qdp`` (created on first use)."""
    d = Path(os.environ.get("QDP_CACHE", Path.home() / ".cache" / "qdp"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def hand_file(robot: str = "panda") -> Path:
    """Where a robot's exported hand geometry lives: ``$QDP_CACHE/hand/<robot>_hand.npz``.

    Written by :mod:`qdp.sim.hand_geometry` (from the installed robot description), read by
    :mod:`qdp.perception.hand`; the path is here because neither of the two may import the other.
    """
    return cache_dir() / "hand" / f"{robot}_hand.npz"
