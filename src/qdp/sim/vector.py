"""Several environments stepping in parallel, in subprocesses (gymnasium's AsyncVectorEnv).

Each worker owns its MuJoCo model; a diverging simulation ends its own episode cleanly (the
environment reports ``info["sim_unstable"]`` instead of raising), so one bad worker never
takes the others down.
"""

from __future__ import annotations

from functools import partial

import gymnasium as gym

from qdp.sim.env import AssemblyEnv


def _make(kwargs: dict) -> gym.Env:
    return AssemblyEnv(**kwargs)


def make_vector_env(num_envs: int, asynchronous: bool = True, **env_kwargs) -> gym.vector.VectorEnv:
    """``num_envs`` copies of :class:`~qdp.sim.env.AssemblyEnv` with the same keywords.

    ``asynchronous=True`` runs each in its own process (``forkserver`` start method, so no
    GL or MuJoCo state is inherited); ``False`` steps them in this process, for debugging.
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be at least 1, got {num_envs}")
    fns = [partial(_make, dict(env_kwargs)) for _ in range(num_envs)]
    if asynchronous:
        return gym.vector.AsyncVectorEnv(fns, context="forkserver", autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
