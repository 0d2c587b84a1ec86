import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def one_leg_env():
    from qdp.sim.env import AssemblyEnv

    env = AssemblyEnv(furniture="one_leg")
    yield env
    env.close()
