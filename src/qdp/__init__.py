"""qdp: the Query-Centric Diffusion Policy for robotic furniture assembly, on MuJoCo."""

import os as _os

# Headless rendering by default; set MUJOCO_GL=osmesa (or glfw with a display) to override.
_os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
SIM_VERSION = "qdp-mujoco-2"
"""Version of the simulated scene and its state layout; stored with every dataset."""
