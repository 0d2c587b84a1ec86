"""MuJoCo simulation: scene building, the robot and its OSC, threads, cameras, environments.

Importing this package registers the gymnasium environments ``qdp/SquareTable-v0`` and
``qdp/OneLeg-v0``.
"""

import gymnasium as _gym

from qdp.sim.core import AssemblySim, SimConfig, SimulationUnstable
from qdp.sim.env import AssemblyEnv
from qdp.sim.vector import make_vector_env

_IDS = {"qdp/SquareTable-v0": "square_table", "qdp/OneLeg-v0": "one_leg"}
for _id, _furniture in _IDS.items():
    if _id not in _gym.registry:
        _gym.register(
            id=_id,
            entry_point="qdp.sim.env:AssemblyEnv",
            kwargs={"furniture": _furniture},
            disable_env_checker=True,
        )

__all__ = ["AssemblySim", "SimConfig", "SimulationUnstable", "AssemblyEnv", "make_vector_env"]
