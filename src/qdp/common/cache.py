"""The folder of derived, rebuildable files (sampled clouds, twisted meshes, surface grids)."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """Folder for derived assets: ``$QDP_CACHE`` or ``~/.cache/qdp`` (created on first use)."""
    d = Path(os.environ.get("QDP_CACHE", Path.home() / ".cache" / "qdp"))
    d.mkdir(parents=True, exist_ok=True)
    return d
