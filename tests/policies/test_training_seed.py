"""A training run is a function of its ``TrainConfig.seed``: the models' initial weights are drawn
after seeding, so two runs of one configuration give identical weights whatever ran before them
in the process, and another seed gives other weights."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file

from qdp.policies.qdp.config import get_preset, override

TINY = get_preset("tiny")


def _weights(run) -> dict[str, torch.Tensor]:
    return load_file(str(run / "model" / "model.safetensors"))


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _train(kind: str, store, out, seed: int):
    if kind == "decoder":
        from qdp.policies.qdp.train import train_decoder

        train_decoder(store, "grasp", out, TINY.decoder, override(TINY.decoder_train, steps=1, seed=seed),
                      progress=False)
    elif kind == "encoder":
        from qdp.policies.qdp.train import train_encoder

        train_encoder(store, out, TINY.encoder, override(TINY.encoder_train, steps=1, seed=seed), progress=False)
    else:
        from qdp.policies.baselines import presets, train_baseline

        cfg, tcfg = presets(kind)["tiny"]
        train_baseline(kind, store, out, cfg, override(tcfg, steps=1, seed=seed), progress=False)
    return _weights(out)


# the encoder (qdp/train.py) and BC (baselines.py) are the fast cases, a few seconds; the decoder's
# three runs take about 15 s on a loaded 2-core machine
@pytest.mark.parametrize("kind", ["encoder", "bc", pytest.param("decoder", marks=pytest.mark.slow),
                                  pytest.param("dp3", marks=pytest.mark.slow)])
def test_two_runs_of_one_config_give_identical_weights(kind, small_store, tmp_path):
    torch.manual_seed(1)
    first = _train(kind, small_store, tmp_path / "a", seed=3)
    torch.rand(1000)  # whatever else the process drew in between
    assert _same(first, _train(kind, small_store, tmp_path / "b", seed=3))
    assert not _same(first, _train(kind, small_store, tmp_path / "c", seed=4))
