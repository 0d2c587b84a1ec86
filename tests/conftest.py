import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


def pytest_sessionstart(session):
    """The derived hand geometry that synthetic clouds read (setup.sh makes it; a fresh cache may lack it)."""
    from qdp.sim.hand_geometry import ensure_hand_file

    ensure_hand_file("panda")
    ensure_hand_file("kinova_gen3")


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def one_leg_env():
    from qdp.sim.env import AssemblyEnv

    env = AssemblyEnv(furniture="one_leg")
    yield env
    env.close()


def _small_cfg():
    from qdp.data.collect import CollectConfig

    return CollectConfig(furniture="one_leg", randomness="low", episodes=2, seed=0, workers=1)


SMALL_STORE_CFG = _small_cfg()


@pytest.fixture(scope="session")
def small_store_cfg():
    """The collection configuration of :func:`small_store` (test modules cannot import conftest)."""
    return SMALL_STORE_CFG


@pytest.fixture(scope="session")
def small_store(tmp_path_factory):
    """Two scripted one_leg demonstrations (Low randomness) in a fresh store."""
    from qdp.data.collect import collect

    path = tmp_path_factory.mktemp("store") / "demo.zarr"
    summary = collect(SMALL_STORE_CFG, path, progress=False)
    assert summary["episodes_in_store"] == 2
    return path


@pytest.fixture(scope="session")
def tiny_policy(small_store, tmp_path_factory):
    """Encoder and four decoders of the tiny preset, two optimiser steps each: ``(root, results)``.

    Seeded first: the models' initial weights are drawn before the training loop seeds itself, so
    without this they would depend on which tests ran before."""
    from qdp.policies.qdp.config import get_preset
    from qdp.policies.qdp.train import train_decoder, train_encoder
    from qdp.training.loop import seed_everything

    seed_everything(0)
    tiny = get_preset("tiny")
    root = tmp_path_factory.mktemp("policy")
    results = {"encoder": train_encoder(small_store, root / "encoder", tiny.encoder, tiny.encoder_train,
                                        progress=False)}
    for s in ("stabilize", "grasp", "insert", "screw"):
        results[s] = train_decoder(small_store, s, root / f"decoder_{s}", tiny.decoder, tiny.decoder_train,
                                   progress=False)
    return root, results
