"""The one training loop: metrics, checkpoints, exported models, resumption and its refusals."""

import json
import shutil

import numpy as np
import pytest

from qdp.policies.qdp.config import get_preset, override
from qdp.policies.registry import load_model
from qdp.training.checkpoint import CheckpointError

TINY = get_preset("tiny")


def test_two_step_training_writes_metrics_checkpoints_and_an_exported_model(tiny_policy):
    root, results = tiny_policy
    for name, res in results.items():
        run = root / ("encoder" if name == "encoder" else f"decoder_{name}")
        assert res.steps == 2 and np.isfinite(res.final_train["loss"]) and "loss" in res.final_val
        lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        assert {x["split"] for x in lines} == {"train", "val"}
        assert (run / "checkpoints" / "latest.txt").read_text() == "step_0000002"
        for f in ("model.safetensors", "ema.safetensors", "optim.safetensors", "meta.json"):
            assert (run / "checkpoints" / "step_0000002" / f).is_file()
        assert (run / "model" / "model.safetensors").is_file()


def test_resume_continues_from_the_latest_checkpoint_and_refuses_another_config(small_store, tmp_path):
    from qdp.policies.qdp.train import train_decoder

    run = tmp_path / "dec"
    tc = override(TINY.decoder_train, steps=2, checkpoint_every=1)
    train_decoder(small_store, "grasp", run, TINY.decoder, tc, progress=False)
    res = train_decoder(small_store, "grasp", run, TINY.decoder, override(tc, steps=4), progress=False)
    assert res.resumed_from == 2 and res.steps == 4
    assert (run / "checkpoints" / "latest.txt").read_text() == "step_0000004"
    with pytest.raises(CheckpointError, match="another configuration"):
        train_decoder(small_store, "grasp", run, TINY.decoder, override(tc, lr=0.5, steps=5), progress=False)


def test_bad_checkpoints_give_clear_errors(tiny_policy, tmp_path):
    root, _ = tiny_policy
    with pytest.raises(CheckpointError, match="expected a 'qdp-decoder'"):
        load_model(root / "encoder", kind="qdp-decoder")
    with pytest.raises(CheckpointError, match="no meta.json"):
        load_model(tmp_path)
    bad = tmp_path / "trunc"
    shutil.copytree(root / "decoder_insert" / "model", bad)
    data = (bad / "model.safetensors").read_bytes()
    (bad / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_model(bad)
    shutil.rmtree(bad)
    shutil.copytree(root / "decoder_insert" / "model", bad)
    meta = json.loads((bad / "meta.json").read_text())
    (bad / "meta.json").write_text(json.dumps({**meta, "schema_version": 99}))
    with pytest.raises(CheckpointError, match="schema 99"):
        load_model(bad)
    (bad / "meta.json").write_text(json.dumps({**meta, "config": {**meta["config"], "down_dims": [8, 16]}}))
    with pytest.raises(CheckpointError, match="does not match"):
        load_model(bad)
    (bad / "meta.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_model(bad)


def test_a_run_of_an_older_version_resumes_when_new_fields_keep_their_defaults():
    from dataclasses import asdict

    from qdp.policies.qdp.config import DecoderConfig
    from qdp.training.loop import with_new_defaults

    now = json.loads(json.dumps(asdict(DecoderConfig())))
    old = {k: v for k, v in now.items() if k not in ("held_offset_std", "timestep_spacing")}
    assert with_new_defaults(old, DecoderConfig()) == now
    changed = json.loads(json.dumps(asdict(override(DecoderConfig(), held_offset_std=(0.004, 0.003)))))
    assert with_new_defaults(old, DecoderConfig()) != changed
