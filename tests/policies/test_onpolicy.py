"""On-policy states for the encoder (qdp collect-states, qdp train encoder --extra-store/--init)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from qdp.data.store import DemoStore, StoreError
from qdp.policies.qdp.config import get_preset

TINY = get_preset("tiny")


@pytest.fixture(scope="module")
def tiny_root(small_store, tmp_path_factory):
    from qdp.policies.qdp.train import train_decoder, train_encoder

    root = tmp_path_factory.mktemp("onp_policy")
    train_encoder(small_store, root / "encoder", TINY.encoder, TINY.encoder_train, progress=False)
    for s in ("stabilize", "grasp", "insert", "screw"):
        train_decoder(small_store, s, root / f"decoder_{s}", TINY.decoder, TINY.decoder_train, progress=False)
    return root


@pytest.fixture(scope="module")
def onp_store(tiny_root, tmp_path_factory):
    from qdp.evaluation.onpolicy import StateCollectConfig, collect_states

    cfg = StateCollectConfig(policy_dir=str(tiny_root), randomness="low", episodes=2, seed=500, envs=2, workers=1)
    path = tmp_path_factory.mktemp("onp") / "states.zarr"
    summary = collect_states(cfg, path, progress=False)
    return cfg, path, summary


@pytest.mark.slow
def test_collected_states_are_the_learned_policys_steps_after_the_expert_prefix(onp_store):
    from qdp.expert.policy import random_assembly_order, task_queries
    from qdp.evaluation.onpolicy import prefix_length
    from qdp.sim.env import AssemblyEnv

    cfg, path, summary = onp_store
    store = DemoStore(path)
    assert store.attrs["source"] == "onpolicy" and store.attrs["collection"] == cfg.identity()
    assert summary["attempted_this_run"] == 2 and store.n_episodes == summary["stored_this_run"] >= 1
    env = AssemblyEnv(furniture="one_leg", randomness="low")
    ends = np.concatenate([[0], store.episode_ends])
    for k, seed in enumerate(store.episode_array("seed")):
        ep = store.episode(k)
        obs, _ = env.reset(seed=int(seed))
        queries = task_queries(env.furniture, random_assembly_order(env.furniture, np.random.default_rng(int(seed)),
                                                                    parts=obs["parts"]))
        first = prefix_length(int(seed), len(queries))
        # the stored steps start with the first query the learned policy executed
        assert tuple(ep["query"][0]) == tuple(queries[first].as_array())
        assert ep["transition"][0] and ends[k + 1] - ends[k] == len(ep["query"])
        # each stored step is a state the simulator was really in: restoring it gives its poses
        t = len(ep["query"]) // 2
        env.set_state(ep["sim_state"][t])
        assert np.allclose(env._obs()["parts"], ep["part_poses"][t], atol=1e-5)
    env.close()


@pytest.mark.slow
def test_collection_resumes_and_refuses_another_policy(onp_store, tiny_root):
    from dataclasses import replace

    from qdp.evaluation.onpolicy import collect_states

    cfg, path, _ = onp_store
    again = collect_states(cfg, path, progress=False)
    assert again["attempted_this_run"] == 0  # every seed already attempted
    with pytest.raises(StoreError, match="collected with"):
        collect_states(replace(cfg, encoder_dir=str(tiny_root / "elsewhere")), path, progress=False)


@pytest.mark.slow
def test_on_policy_actions_are_never_imitated(onp_store, tmp_path):
    from qdp.policies.baselines import presets, train_baseline
    from qdp.policies.qdp.train import train_decoder

    _, path, _ = onp_store
    with pytest.raises(ValueError, match="on-policy states"):
        train_decoder(path, "grasp", tmp_path / "d", TINY.decoder, TINY.decoder_train, progress=False)
    cfg, tcfg = presets("bc")["tiny"]
    with pytest.raises(ValueError, match="on-policy states"):
        train_baseline("bc", path, tmp_path / "bc", cfg, tcfg, progress=False)


@pytest.mark.slow
def test_encoder_fine_tunes_on_demonstrations_plus_on_policy_states(small_store, onp_store, tiny_root, tmp_path):
    from qdp.policies.qdp.train import train_encoder
    from qdp.policies.registry import load_model

    _, path, _ = onp_store
    res = train_encoder(small_store, tmp_path / "enc", TINY.encoder, TINY.encoder_train, progress=False,
                        extra_stores=[path], extra_fraction=0.5, init=tiny_root / "encoder", extra_bound=1e3)
    assert res.steps == TINY.encoder_train.steps and np.isfinite(res.final_train["loss"])
    meta = json.loads((tmp_path / "enc" / "config.json").read_text())
    assert meta["extra_stores"][0]["store"] == str(path) and meta["extra_stores"][0]["source"] == "onpolicy"
    assert meta["init"] == str(tiny_root / "encoder") and "steps_dropped_out_of_range" in meta["extra_stores"][0]
    before, after = load_model(tiny_root / "encoder"), load_model(tmp_path / "enc")
    for k in ("points", "ee", "target"):  # fine-tuning keeps the initial encoder's normalisers
        assert np.allclose(before.normalizers[k].scale, after.normalizers[k].scale)
    moved = [not np.allclose(a.detach().numpy(), b.detach().numpy()) for a, b in
             zip(before.state_dict().values(), after.state_dict().values()) if a.dtype.is_floating_point]
    assert any(moved)
    with pytest.raises(ValueError, match="no step of this store"):  # two tiny demos span almost nothing
        train_encoder(small_store, tmp_path / "enc3", TINY.encoder, TINY.encoder_train, progress=False,
                      extra_stores=[path], init=tiny_root / "encoder", extra_bound=1e-3)
    with pytest.raises(ValueError, match="extra_fraction"):
        train_encoder(small_store, tmp_path / "enc2", TINY.encoder, TINY.encoder_train, progress=False,
                      extra_stores=[path], extra_fraction=1.0)


def test_cli_refuses_shape_flags_with_init(tmp_path, capsys):
    from qdp.cli.main import main

    rc = main(["train", "encoder", "--store", "x.zarr", "--init", "runs/x/encoder", "--rotation", "quat",
               "--out", str(tmp_path)])
    assert rc != 0
    assert "--init fine-tunes" in capsys.readouterr().err


def test_steps_outside_the_target_range_are_dropped(small_store):
    import torch

    from qdp.models import Normalizer
    from qdp.perception import SyntheticCloud
    from qdp.policies.qdp.datasets import EncoderDataset

    ds = EncoderDataset(small_store, SyntheticCloud("one_leg", n_points=64), "rotinv")
    tg = ds.targets
    y = np.concatenate([tg["part_pos"], tg["part_rot"], tg["contact_pos"]], -1)
    assert ds.keep_within(Normalizer.fit(y), bound=1.0 + 1e-4) == 0  # the data's own range keeps everything
    n0 = len(ds)
    has = tg["contact_mask"] > 0
    lo, hi = np.percentile(y, 10, axis=0), np.percentile(y, 90, axis=0)
    lo[-3:], hi[-3:] = np.percentile(y[has, -3:], 10, axis=0), np.percentile(y[has, -3:], 90, axis=0)
    narrow = Normalizer(lo, hi)  # the middle 80 % of each column
    dropped = ds.keep_within(narrow, bound=1.0)
    assert 0 < dropped < n0 and len(ds) == n0 - dropped == len(ds.ee) == len(ds.targets["part_pos"])
    left = np.concatenate([ds.targets["part_pos"], ds.targets["part_rot"], ds.targets["contact_pos"]], -1)
    ln = narrow.normalize(torch.as_tensor(left, dtype=torch.float32)).numpy()
    ln[ds.targets["contact_mask"] == 0, -3:] = 0.0
    assert np.abs(ln).max() <= 1.0 + 1e-5
    ds[0]  # items still compose
