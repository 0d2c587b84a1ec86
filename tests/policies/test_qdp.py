"""QDP's models: saving and loading, reference outputs, the ablations, sampling, augmentation, tracing."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from qdp.models import Normalizer
from qdp.policies.qdp.config import get_preset, override
from qdp.policies.registry import load_model
from qdp.policies.qdp.runtime import QdpPolicy, load_qdp

TINY = get_preset("tiny")
REFERENCE = Path(__file__).resolve().parents[1] / "data" / "qdp_reference.json"


def test_save_load_round_trip_reproduces_outputs_exactly(tiny_policy):
    root, _ = tiny_policy
    enc = load_model(root / "encoder")
    enc2 = load_model(root / "encoder" / "model")
    g = torch.Generator().manual_seed(0)
    pts, ee = torch.rand(2, TINY.encoder.n_points, 3, generator=g), torch.rand(2, 10, generator=g)
    q = torch.tensor([[2, 1, 0], [1, 0, -1]])
    a, b = enc.estimate(pts, ee, q), enc2.estimate(pts, ee, q)
    assert all(torch.equal(a[k], b[k]) for k in a)
    dec, dec2 = load_model(root / "decoder_insert"), load_model(root / "decoder_insert")
    cond = torch.rand(2, dec.cfg.n_obs_steps, dec.cond_dim, generator=g)
    x = dec.sample(cond, generator=torch.Generator().manual_seed(3))
    y = dec2.sample(cond, generator=torch.Generator().manual_seed(3))
    assert x.shape == (2, dec.cfg.horizon, 10) and torch.equal(x, y)


def _reference_outputs():
    """Outputs of freshly seeded tiny models on fixed inputs (guards silent numerical changes)."""
    from qdp.policies.qdp.decoder import SkillDecoder, cond_dim, feature_dim
    from qdp.policies.qdp.encoder import QueryCentricEncoder

    torch.manual_seed(1234)
    ones = lambda n: Normalizer(-np.ones(n), np.ones(n))
    enc = QueryCentricEncoder(TINY.encoder, 4, 5, 4, {"points": ones(3), "ee": ones(10), "target": ones(8)}).eval()
    cd = cond_dim(TINY.decoder)
    dec = SkillDecoder(TINY.decoder, 2, {"cond": ones(feature_dim(TINY.decoder)), "action": ones(10)}).eval()
    g = torch.Generator().manual_seed(7)
    pts, ee = torch.rand(1, 16, 3, generator=g), torch.rand(1, 10, generator=g)
    e = enc.estimate(pts, ee, torch.tensor([[2, 1, 0]]))
    a = dec.sample(torch.rand(1, TINY.decoder.n_obs_steps, cd, generator=g), generator=torch.Generator().manual_seed(5))
    return {"encoder": torch.cat([e["part_pos"], e["part_rot"], e["contact_pos"]], -1)[0].tolist(),
            "decoder_first_action": a[0, 0].tolist()}


def test_outputs_match_the_stored_reference():
    out = _reference_outputs()
    if not REFERENCE.is_file():  # pragma: no cover - written once, then committed
        REFERENCE.parent.mkdir(parents=True, exist_ok=True)
        REFERENCE.write_text(json.dumps(out, indent=1))
        pytest.skip("reference written; commit tests/data/qdp_reference.json")
    ref = json.loads(REFERENCE.read_text())
    for k in ref:
        assert np.allclose(out[k], ref[k], rtol=1e-4, atol=1e-5), k


def test_without_query_the_encoder_estimates_every_part_and_reads_out_the_queried_one(small_store, tmp_path):
    from qdp.policies.qdp.train import train_encoder

    cfg = override(TINY.encoder, query=False)
    res = train_encoder(small_store, tmp_path / "enc", cfg, TINY.encoder_train, progress=False)
    assert np.isfinite(res.final_train["loss"])
    enc = load_model(tmp_path / "enc")
    n = enc.net
    assert n.head.out_features == n.n_parts * (3 + enc.rot_dim) + n.n_contacts * 3
    pts, ee = torch.rand(2, cfg.n_points, 3), torch.rand(2, 10)
    q = torch.tensor([[2, 1, 0], [2, 3, 2]])
    out = enc.estimate(pts, ee, q)
    raw = enc.normalizers["target"]  # the joint estimate's slots for part 1 / contact 0 equal the read-out
    full = enc.net(enc.normalizers["points"].normalize(pts), enc.normalizers["ee"].normalize(ee), q)
    part1 = full[0, 1 * (3 + enc.rot_dim):1 * (3 + enc.rot_dim) + 3]
    assert torch.allclose(raw.unnormalize(torch.cat([part1, torch.zeros(3 + enc.rot_dim)]))[:3], out["part_pos"][0], atol=1e-5)
    # a different query reads a different slot of the same joint estimate
    assert not torch.allclose(out["part_pos"][0], out["part_pos"][1])


def test_refinement_stage_trains_and_corrects_around_the_coarse_estimate(small_store, tmp_path):
    from qdp.policies.qdp.encoder import nearest_points
    from qdp.policies.qdp.train import train_encoder

    pts = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [0.1, 0, 0], [5.0, 0, 0]]])
    near = nearest_points(pts, torch.tensor([[0.0, 0, 0]]), 2)
    assert np.allclose(sorted(near[0, :, 0].tolist()), [0.0, 0.1])
    assert nearest_points(pts, torch.zeros(1, 3), 6).shape == (1, 6, 3)  # fewer points: repeated
    cfg = override(TINY.encoder, refine=True, refine_points=16)
    res = train_encoder(small_store, tmp_path / "enc", cfg, TINY.encoder_train, progress=False)
    assert np.isfinite(res.final_train["loss"]) and "coarse_part_pos_mm" in res.final_train
    enc = load_model(tmp_path / "enc")
    assert enc.refiner is not None
    out = enc.estimate(torch.rand(2, cfg.n_points, 3), torch.rand(2, 10), torch.tensor([[2, 1, 0], [1, 2, -1]]))
    assert out["part_pos"].shape == (2, 3) and out["part_rot"].shape == (2, enc.rot_dim)


def test_trailing_spacing_starts_from_the_last_training_step_and_bad_spacings_are_refused(tiny_policy):
    from qdp.models.diffusion import make_schedulers

    _, lead = make_schedulers(100, spacing="leading")
    _, trail = make_schedulers(100, spacing="trailing")
    lead.set_timesteps(4)
    trail.set_timesteps(4)
    assert lead.timesteps.tolist() == [75, 50, 25, 0] and trail.timesteps.tolist()[0] == 99
    with pytest.raises(ValueError, match="unknown DDIM timestep spacing"):
        make_schedulers(100, spacing="middle")
    root, _ = tiny_policy
    dec = load_model(root / "decoder_insert")
    cond = torch.rand(2, dec.cfg.n_obs_steps, dec.cond_dim, generator=torch.Generator().manual_seed(0))
    a = dec.sample(cond, generator=torch.Generator().manual_seed(3), steps=2, spacing="trailing")
    b = dec.sample(cond, generator=torch.Generator().manual_seed(3), steps=2)
    assert a.shape == b.shape and not torch.allclose(a, b)
    decs = {s: root / f"decoder_{s}" for s in ("stabilize", "grasp", "insert", "screw")}
    with pytest.raises(ValueError, match="unknown DDIM timestep spacing"):
        load_qdp("one_leg", decs, root / "encoder", timestep_spacing="middle")


def test_held_offset_augmentation_moves_the_held_part_and_the_actions_oppositely():
    from qdp.policies.qdp.decoder import shift_held_part

    torch.manual_seed(0)
    cond, act = torch.rand(200, 2, 20), torch.rand(200, 16, 10)
    act[:100, :, 9] = 1.0  # held over the whole chunk
    act[100:, :, 9] = 1.0
    act[100:, 12:, 9] = -1.0  # released inside the chunk
    c0, a0 = cond.clone(), act.clone()
    c, a = shift_held_part(cond, act, (0.004, 0.003), 0.006, 1.0)
    assert torch.equal(cond, c0) and torch.equal(act, a0)  # inputs untouched
    d = c[:, 0, :3] - cond[:, 0, :3]
    assert torch.allclose(c[:, 1, :3] - cond[:, 1, :3], d, atol=1e-6)
    assert torch.allclose(a[..., :3] - act[..., :3], -d[:, None].expand(-1, 16, -1), atol=1e-6)
    assert torch.equal(c[..., 3:], cond[..., 3:]) and torch.equal(a[..., 3:], act[..., 3:])
    assert (d[:100].norm(dim=-1) > 0).all() and (d[:100].norm(dim=-1) <= 0.006 + 1e-6).all()
    assert torch.equal(d[100:], torch.zeros_like(d[100:]))
    _, a_none = shift_held_part(cond, act, (0.004, 0.003), 0.006, 0.0)
    assert torch.equal(a_none, act)


def test_the_cpu_preset_augments_only_the_insert_decoder():
    cpu = get_preset("cpu")
    assert cpu.decoder_for("insert").held_offset_std == (0.004, 0.003)
    assert all(cpu.decoder_for(s).held_offset_std == (0.0, 0.0) for s in ("stabilize", "grasp", "screw"))
    assert [cpu.decoder_train_for(s).steps for s in ("stabilize", "grasp", "insert", "screw")] == [3000, 8000, 8000, 8000]


def test_decoder_training_records_the_augmentation_and_refuses_bad_values(small_store, tmp_path):
    from qdp.policies.qdp.decoder import SkillDecoder
    from qdp.policies.qdp.train import train_decoder

    cfg = override(TINY.decoder, held_offset_std=(0.004, 0.003))
    res = train_decoder(small_store, "insert", tmp_path / "decoder_insert", cfg, TINY.decoder_train, progress=False)
    assert res.steps == 2
    assert load_model(tmp_path / "decoder_insert").cfg.held_offset_std == (0.004, 0.003)
    with pytest.raises(ValueError, match="held_offset_std"):
        train_decoder(small_store, "insert", tmp_path / "bad", override(TINY.decoder, held_offset_std=(-0.1, 0.0)),
                      TINY.decoder_train, progress=False)


@pytest.mark.slow
def test_traced_decoders_sample_what_the_eager_ones_do(tiny_policy):
    """``QdpPolicy(jit=True)`` / ``qdp eval --jit``: the U-Net traced and frozen by TorchScript, one
    trace per batch size, gives the eager network's chunks up to float rounding."""
    root, _ = tiny_policy
    dec = load_model(root / "decoder_insert")
    for B in (1, 3):
        cond = torch.randn(B, dec.cfg.n_obs_steps, dec.cond_dim)
        eager = dec.use_jit(False).sample(cond, generator=torch.Generator().manual_seed(0))
        traced = dec.use_jit(True).sample(cond, generator=torch.Generator().manual_seed(0))
        assert traced.shape == eager.shape and torch.allclose(traced, eager, atol=1e-4)
        traces = list(dec._traced._traced.values())
        assert len(traces) == 1 and isinstance(traces[0], torch.jit.ScriptModule)  # traced, not the eager fallback
    dec.use_jit(False)
