"""Model and training configurations refuse values they cannot use, naming the field, the value
and what is allowed; every preset and the shipped checkpoints' configurations pass."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from qdp.policies.bc.modeling import BC_PRESETS, BcConfig
from qdp.policies.dp3.modeling import DP3_PRESETS, Dp3Config
from qdp.policies.qdp.config import (PRESETS, DecoderConfig, EncoderConfig, Preset, TrainConfig, from_dict,
                                     override)

SHIPPED = Path(__file__).resolve().parents[2] / "checkpoints" / "qdp_cpu_square_table"

BAD = [  # config class, fields, what the message must say
    (EncoderConfig, dict(pool="avg"), r"pool 'avg' is not one of \['max', 'maxmean'\]"),
    (EncoderConfig, dict(n_points=-5), r"n_points must be an integer >= 1, got -5"),
    (EncoderConfig, dict(n_points=10.5), r"n_points must be an integer"),
    (EncoderConfig, dict(rotation="euler"), r"rotation 'euler' is not one of \['rotinv', 'quat'\]"),
    (EncoderConfig, dict(frame="camera"), r"frame 'camera' is not one of \['world', 'ee'\]"),
    (EncoderConfig, dict(dropout=1.0), r"dropout must be a number in \[0.0, 1.0\)"),
    (EncoderConfig, dict(dropout=-0.1), r"dropout"),
    (EncoderConfig, dict(query="no"), r"query must be True or False, got 'no'"),
    (EncoderConfig, dict(refine=None), r"refine must be True or False"),
    (EncoderConfig, dict(pointnet_dims=()), r"pointnet_dims must hold at least 1 value"),
    (EncoderConfig, dict(pointnet_dims=(64, 0)), r"pointnet_dims must be a tuple of integers >= 1"),
    (EncoderConfig, dict(fusion_dims=(32, -1)), r"fusion_dims"),
    (EncoderConfig, dict(embed_dim=0), r"embed_dim must be an integer >= 1"),
    (EncoderConfig, dict(ee_dim=0), r"ee_dim"),
    (EncoderConfig, dict(point_feat=0), r"point_feat"),
    (EncoderConfig, dict(refine_points=0), r"refine_points"),
    (EncoderConfig, dict(refine_dims=()), r"refine_dims"),
    (EncoderConfig, dict(refine_feat=0), r"refine_feat"),
    (EncoderConfig, dict(refine_scale=0.0), r"refine_scale must be a number > 0.0"),
    (EncoderConfig, dict(refine_center_noise=-0.001), r"refine_center_noise must be a number >= 0.0"),
    (EncoderConfig, dict(beta=-1.0), r"beta must be a number >= 0.0"),
    (EncoderConfig, dict(alpha=0.0, beta=0.0, gamma=0.0), r"all 0"),
    (EncoderConfig, dict(screw_cap=0), r"screw_cap must be an integer >= 1 or None"),
    (EncoderConfig, dict(alpha=float("nan")), r"alpha must be a number"),
    (DecoderConfig, dict(horizon=12, down_dims=(16, 32, 64, 128)), r"horizon 12 must be divisible by 8"),
    (DecoderConfig, dict(horizon=0), r"horizon must be an integer >= 1"),
    (DecoderConfig, dict(n_obs_steps=0), r"n_obs_steps must be an integer in \[1, 16\]"),
    (DecoderConfig, dict(n_action_steps=16), r"n_action_steps must be an integer in \[1, 15\]"),
    (DecoderConfig, dict(down_dims=()), r"down_dims must hold at least 1 value"),
    (DecoderConfig, dict(step_embed_dim=63), r"step_embed_dim must be even"),
    (DecoderConfig, dict(step_embed_dim=2), r"step_embed_dim must be an integer >= 4"),
    (DecoderConfig, dict(kernel_size=4), r"kernel_size must be odd"),
    (DecoderConfig, dict(n_groups=3), r"n_groups 3 must divide every width in down_dims"),
    (DecoderConfig, dict(train_steps=0), r"train_steps must be an integer >= 1"),
    (DecoderConfig, dict(inference_steps=101), r"inference_steps must be an integer in \[1, 100\]"),
    (DecoderConfig, dict(timestep_spacing="middle"),
     r"timestep_spacing 'middle' is not one of \['leading', 'trailing', 'linspace'\]"),
    (DecoderConfig, dict(rotation="euler"), r"rotation 'euler'"),
    (DecoderConfig, dict(relative=1), r"relative must be True or False"),
    (DecoderConfig, dict(cond_noise_pos=-1e-3), r"cond_noise_pos must be a number >= 0.0"),
    (DecoderConfig, dict(cond_noise_rot=-1e-3), r"cond_noise_rot"),
    (DecoderConfig, dict(screw_cap=0), r"screw_cap"),
    (DecoderConfig, dict(held_offset_std=(-0.1, 0.0)), r"held_offset_std must be a tuple of 2 numbers >= 0.0"),
    (DecoderConfig, dict(held_offset_std=(0.004,)), r"held_offset_std"),
    (DecoderConfig, dict(held_offset_max=-0.01), r"held_offset_max"),
    (DecoderConfig, dict(held_offset_prob=1.5), r"held_offset_prob must be a number in \[0.0, 1.0\]"),
    (TrainConfig, dict(steps=0), r"steps must be an integer >= 1, got 0"),
    (TrainConfig, dict(batch_size=0), r"batch_size"),
    (TrainConfig, dict(lr=0.0), r"lr must be a number > 0.0"),
    (TrainConfig, dict(weight_decay=-1.0), r"weight_decay"),
    (TrainConfig, dict(warmup_steps=-1), r"warmup_steps must be an integer >= 0"),
    (TrainConfig, dict(ema="yes"), r"ema must be True or False"),
    (TrainConfig, dict(ema_power=0.0), r"ema_power"),
    (TrainConfig, dict(val_every=0), r"val_every"),
    (TrainConfig, dict(val_batches=0), r"val_batches"),
    (TrainConfig, dict(checkpoint_every=0), r"checkpoint_every"),
    (TrainConfig, dict(log_every=0), r"log_every"),
    (TrainConfig, dict(seed=-1), r"seed must be an integer >= 0"),
    (TrainConfig, dict(device="gpu"), r"device 'gpu' is not one of \['auto', 'cpu', 'cuda', 'mps'\] or cuda:<N>"),
    (TrainConfig, dict(num_workers=-1), r"num_workers"),
    (TrainConfig, dict(val_ratio=1.0), r"val_ratio must be a number in \[0.0, 1.0\)"),
    (TrainConfig, dict(threads=0), r"threads must be an integer >= 1 or None"),
    (BcConfig, dict(n_points=0), r"BcConfig: n_points"),
    (BcConfig, dict(pointnet_dims=()), r"pointnet_dims"),
    (BcConfig, dict(point_feat=0), r"point_feat"),
    (BcConfig, dict(state_dims=(0,)), r"state_dims"),
    (BcConfig, dict(head_dims=(0,)), r"head_dims"),
    (BcConfig, dict(dropout=2.0), r"dropout"),
    (BcConfig, dict(table="no"), r"table must be True or False"),
    (BcConfig, dict(n_action_steps=20), r"n_action_steps must be an integer in \[1, 15\]"),
    (Dp3Config, dict(n_points=0), r"Dp3Config: n_points"),
    (Dp3Config, dict(encoder_dims=()), r"encoder_dims"),
    (Dp3Config, dict(state_dims=()), r"state_dims must hold at least 1 value"),
    (Dp3Config, dict(horizon=10), r"horizon 10 must be divisible by 4"),
    (Dp3Config, dict(n_groups=5), r"n_groups"),
    (Dp3Config, dict(kernel_size=2), r"kernel_size must be odd"),
    (Dp3Config, dict(step_embed_dim=7), r"step_embed_dim"),
    (Dp3Config, dict(inference_steps=0), r"inference_steps must be an integer in \[1, 100\]"),
]


@pytest.mark.parametrize("cls, kw, msg", BAD, ids=[f"{c.__name__}-{'-'.join(k)}" for c, k, _ in BAD])
def test_bad_values_are_refused_naming_field_value_and_choices(cls, kw, msg):
    with pytest.raises(ValueError, match=msg) as e:
        cls(**kw)
    assert str(e.value).startswith(cls.__name__ + ":")


def test_every_problem_is_listed_at_once():
    with pytest.raises(ValueError) as e:
        EncoderConfig(pool="avg", n_points=-5)
    assert str(e.value) == "EncoderConfig: n_points must be an integer >= 1, got -5; pool 'avg' is not one of " \
                           "['max', 'maxmean']"


def test_override_and_from_dict_are_checked_too():
    with pytest.raises(ValueError, match="pool 'avg'"):
        override(EncoderConfig(), pool="avg")
    with pytest.raises(ValueError, match="inference_steps"):
        from_dict(DecoderConfig, {"inference_steps": 0})


@pytest.mark.parametrize("kw, msg", [
    (dict(decoder_steps={"insrt": 100}), r"decoder_steps has unknown skills \['insrt'\]"),
    (dict(decoder_steps={"insert": 0}), r"'insert': must be an integer >= 1"),
    (dict(decoder_skill={"insert": {"held_offset": 1}}), r"DecoderConfig has no fields \['held_offset'\]"),
    (dict(decoder_skill={"insert": {"held_offset_std": (-1.0, 0.0)}}), r"DecoderConfig: held_offset_std"),
])
def test_presets_refuse_unknown_skills_and_bad_per_skill_overrides(kw, msg):
    with pytest.raises(ValueError, match=msg):
        Preset(**kw)


def test_every_preset_and_the_shipped_checkpoints_pass():
    for p in PRESETS.values():
        for s in ("stabilize", "grasp", "insert", "screw"):
            p.decoder_for(s), p.decoder_train_for(s)
    for presets in (BC_PRESETS, DP3_PRESETS):
        assert set(presets) == {"cpu", "paper", "tiny"}
    for run in sorted(SHIPPED.iterdir()):
        if run.is_dir():
            meta = json.loads((run / "meta.json").read_text())
            from_dict(EncoderConfig if run.name == "encoder" else DecoderConfig, meta["config"])


def test_avg_pooling_is_refused_where_the_network_is_built():
    from qdp.models import PointNet

    with pytest.raises(ValueError, match="pool must be 'max' or 'maxmean'"):
        PointNet(3, (8,), 8, pool="avg")
