"""QDP's low level: models, the training loop, checkpoints and the skill runtime in the simulator."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from qdp.assembly.skills import NO_CONTACT, Query, Skill
from qdp.models import EMA, ConditionalUnet1D, Normalizer, PointNet
from qdp.policies.qdp.config import get_preset, override
from qdp.policies.qdp.io import load_model
from qdp.policies.qdp.runtime import QdpPolicy, TerminalConfig, load_qdp
from qdp.policies.qdp.states import leg_swing, part_rotation
from qdp.training.checkpoint import CheckpointError

TINY = get_preset("tiny")
REFERENCE = Path(__file__).resolve().parents[1] / "data" / "qdp_reference.json"


# ------------------------------------------------------------------------ blocks
def test_pointnet_is_invariant_to_point_order_and_gives_the_feature_size():
    torch.manual_seed(0)
    net = PointNet(3, (16, 32), 24).eval()
    x = torch.randn(2, 50, 3)
    y = net(x)
    assert y.shape == (2, 24)
    assert torch.allclose(net(x[:, torch.randperm(50)]), y, atol=1e-6)


def test_unet_keeps_the_chunk_shape_and_uses_the_condition():
    torch.manual_seed(0)
    net = ConditionalUnet1D(10, 12, 16, (16, 32, 64), n_groups=4).eval()
    x, c = torch.randn(3, 16, 10), torch.randn(3, 12)
    y = net(x, torch.tensor([1, 5, 9]), c)
    assert y.shape == x.shape
    assert not torch.allclose(net(x, torch.tensor([1, 5, 9]), c + 1.0), y)
    with pytest.raises(ValueError, match="divisible"):
        net(torch.randn(1, 10, 10), 0, torch.randn(1, 12))
    with pytest.raises(ValueError, match="global_cond"):
        net(x, 0, torch.randn(3, 5))


def test_inference_convolution_matches_pytorchs_and_training_keeps_autograd():
    from qdp.models.unet1d import Conv1d

    torch.manual_seed(0)
    for k, B in ((5, 1), (5, 3), (1, 2)):
        conv = Conv1d(12, 20, k, padding=k // 2)
        ref = torch.nn.Conv1d(12, 20, k, padding=k // 2)
        ref.load_state_dict(conv.state_dict())
        x = torch.randn(B, 12, 8)
        with torch.no_grad():
            y = conv(x)
            assert y.shape == (B, 20, 8) and torch.allclose(y, ref(x), atol=1e-5)
    y = conv(torch.randn(2, 12, 8, requires_grad=True))
    y.sum().backward()
    assert conv.weight.grad is not None


def test_precomputed_films_give_the_per_block_output_and_sampling_uses_them():
    from qdp.models.diffusion import ddim_sample, ddim_sample_unet, make_schedulers

    torch.manual_seed(0)
    net = ConditionalUnet1D(10, 12, 16, (16, 32, 64), n_groups=4).eval()
    x, c, ts = torch.randn(3, 16, 10), torch.randn(3, 12), torch.tensor([90, 41, 3])
    with torch.no_grad():
        films = net.films(ts, c)
        assert films.shape[:2] == (3, 3)
        for k, t in enumerate(ts):
            assert torch.allclose(net(x, t, c), net(x, films=films[k]), atol=1e-5)
        _, ddim = make_schedulers()
        a = ddim_sample_unet(net, c, (3, 16, 10), ddim, 4, c, torch.Generator().manual_seed(1))
        b = ddim_sample(lambda y, t: net(y, t, c), (3, 16, 10), ddim, 4, c, torch.Generator().manual_seed(1))
        assert torch.allclose(a, b, atol=1e-5)
    with pytest.raises(ValueError, match="films must be"):
        net(x, films=films[0][:, :5])
    with pytest.raises(ValueError, match="timestep or precomputed films"):
        net(x)


def test_normalizer_round_trip_and_constant_features():
    x = np.array([[0.0, 5.0, 1.0], [2.0, 5.0, 3.0]])
    n = Normalizer.fit(x)
    t = torch.tensor(x, dtype=torch.float32)
    y = n.normalize(t)
    assert torch.allclose(y[:, 0], torch.tensor([-1.0, 1.0])) and torch.all(y[:, 1] == 0)
    assert torch.allclose(n.unnormalize(y), t, atol=1e-6)
    assert torch.allclose(Normalizer.from_state_dict(n.state_dict()).normalize(t), y)
    with pytest.raises(ValueError, match="size 3"):
        n.normalize(torch.zeros(2, 4))


def test_ema_warms_up_then_averages():
    m = torch.nn.Linear(2, 1)
    e = EMA(m)
    assert e.decay() == 0.0  # first update copies the weights
    e.step = 10_000
    assert 0.99 < e.decay() <= 0.9999


def test_rotation_invariant_form_ignores_turns_about_the_part_axis():
    from qdp.assembly.furniture import get_furniture
    from qdp.assembly.transforms import axis_angle_to_quat, mat_to_quat, quat_to_mat

    spec = get_furniture("square_table")
    leg, top = spec.part_id("leg1"), spec.part_id(spec.base)
    tilt = axis_angle_to_quat(np.array([1.0, 0, 0]), 0.2)
    R0 = quat_to_mat(tilt)
    twist = quat_to_mat(axis_angle_to_quat(np.array([0, 1.0, 0]), 0.7))  # about the part's own y axis
    a = part_rotation(spec, np.array(leg), mat_to_quat(R0))
    b = part_rotation(spec, np.array(leg), mat_to_quat(R0 @ twist))
    assert np.allclose(a, b, atol=1e-9)
    # a standing leg (y up) has zero swing; tilting it by 0.2 rad about x gives |swing| = 0.2
    up = mat_to_quat(np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]))
    assert np.allclose(part_rotation(spec, np.array(leg), up), 0.0, atol=1e-9)
    assert np.isclose(np.linalg.norm(leg_swing(quat_to_mat(axis_angle_to_quat(np.array([1.0, 0, 0]), 0.2)
                                                           ) @ quat_to_mat(up))), 0.2)
    # the tabletop: a quarter turn in the table plane looks the same, an eighth does not
    yaw = lambda t: mat_to_quat(quat_to_mat(axis_angle_to_quat(np.array([0, 0, 1.0]), t)) @ quat_to_mat(up))
    f = lambda t: part_rotation(spec, np.array(top), yaw(t))
    assert np.allclose(f(0.3), f(0.3 + np.pi / 2), atol=1e-9)
    assert not np.allclose(f(0.3), f(0.3 + np.pi / 4), atol=1e-3)


# ----------------------------------------------------------------- training
@pytest.fixture(scope="module")
def tiny_policy(small_store, tmp_path_factory):
    """Encoder and four decoders of the tiny preset, two optimiser steps each."""
    from qdp.policies.qdp.train import train_decoder, train_encoder

    root = tmp_path_factory.mktemp("policy")
    results = {"encoder": train_encoder(small_store, root / "encoder", TINY.encoder, TINY.encoder_train,
                                        progress=False)}
    for s in ("stabilize", "grasp", "insert", "screw"):
        results[s] = train_decoder(small_store, s, root / f"decoder_{s}", TINY.decoder, TINY.decoder_train,
                                   progress=False)
    return root, results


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


# --------------------------------------------------------------- bad input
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


def test_bad_queries_and_observations_are_refused(tiny_policy, one_leg_env):
    root, _ = tiny_policy
    dec = {s: root / f"decoder_{s}" for s in ("stabilize", "grasp", "insert", "screw")}
    pol = load_qdp("one_leg", dec, root / "encoder")
    obs, _ = one_leg_env.reset(seed=0)
    with pytest.raises(ValueError, match="part 7 does not exist"):
        pol.act(obs, Query(Skill.GRASP, 7, NO_CONTACT))
    with pytest.raises(ValueError, match="contact 9 does not exist"):
        pol.act(obs, Query(Skill.INSERT, 1, 9))
    with pytest.raises(ValueError, match="wrong shape"):
        pol.act({**obs, "parts": obs["parts"][:1]}, Query(Skill.GRASP, 1, NO_CONTACT))
    with pytest.raises(ValueError, match="lacks"):
        pol.act({"robot": obs["robot"]}, Query(Skill.GRASP, 1, NO_CONTACT))
    with pytest.raises(ValueError, match="inference_steps must be between 1 and"):
        load_qdp("one_leg", dec, root / "encoder", inference_steps=0)
    only_grasp = load_qdp("one_leg", {"grasp": dec["grasp"]}, root / "encoder")
    with pytest.raises(ValueError, match="no decoder for skill insert"):
        only_grasp.act(obs, Query(Skill.INSERT, 1, 0))


# ------------------------------------------------------------------ runtime
def test_runtime_executes_chunks_of_eight_and_times_out(tiny_policy, one_leg_env):
    root, _ = tiny_policy
    dec = {s: root / f"decoder_{s}" for s in ("stabilize", "grasp", "insert", "screw")}
    term = TerminalConfig(timeouts={Skill.STABILIZE: 10, Skill.GRASP: 10, Skill.INSERT: 10, Skill.SCREW: 10})
    pol = load_qdp("one_leg", dec, root / "encoder", terminal=term)
    calls = []
    d = pol.decoders[Skill.STABILIZE]
    orig = d.sample
    d.sample = lambda *a, **k: calls.append(1) or orig(*a, **k)
    obs, _ = one_leg_env.reset(seed=0)
    q = Query(Skill.STABILIZE, one_leg_env.furniture.part_id(one_leg_env.furniture.base), NO_CONTACT)
    steps = 0
    while not pol.done(obs, q):
        a = pol.act(obs, q)
        assert a.shape == (10,) and np.all(np.isfinite(a))
        obs, *_ = one_leg_env.step(a)
        steps += 1
    assert steps == 10 and len(calls) == 2  # chunks at steps 0 and 8; the time-out ends the skill


def test_terminal_check_on_true_states_agrees_with_the_expert(tiny_policy, one_leg_env):
    """After each skill of the scripted expert, QDP-A's terminal check of that skill says done."""
    from qdp.expert.policy import ExpertPolicy, task_queries

    root, _ = tiny_policy
    spec = one_leg_env.furniture
    dec = {s: root / f"decoder_{s}" for s in ("stabilize", "grasp", "insert", "screw")}
    pol = load_qdp("one_leg", dec, None)
    obs, _ = one_leg_env.reset(seed=1)
    hole = 0
    queries = task_queries(spec, [(spec.part_id(spec.targets[0]), hole)])
    expert = ExpertPolicy(spec, seed=1)
    for q in queries:
        assert not pol.done(obs, q)
        pol.act(obs, q)  # QDP-A sees the state at the skill's start
        if q.skill == Skill.SCREW:  # an inserted, unscrewed leg is not judged screwed
            pol.slots[0].last = pol.estimate([obs], [q])[0]
            assert not pol.done(obs, q)
        for _ in range(600):
            if expert.done(obs, q):
                break
            obs, *_ = one_leg_env.step(expert.act(obs, q))
        assert expert.done(obs, q)
        pol.estimate([obs], [q])
        pol.slots[0].last = pol.estimate([obs], [q])[0]
        assert pol.done(obs, q), q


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


def test_insert_keeps_the_leg_until_it_is_estimated_at_the_hole(tiny_policy, one_leg_env):
    """The insert decoder cannot see whether the thread caught: an open-gripper action is held
    closed while the leg is away from the hole, and passed through once it is there."""
    from collections import deque

    from qdp.expert.policy import ExpertPolicy, task_queries
    from qdp.policies.qdp.runtime import TerminalConfig

    root, _ = tiny_policy
    spec = one_leg_env.furniture
    dec = {s: root / f"decoder_{s}" for s in ("stabilize", "grasp", "insert", "screw")}
    obs, _ = one_leg_env.reset(seed=2)
    leg, hole = spec.part_id(spec.targets[0]), 1
    stab, grasp, insert, _ = task_queries(spec, [(leg, hole)])
    expert = ExpertPolicy(spec, seed=2)
    for q in (stab, grasp):
        for _ in range(300):
            if expert.done(obs, q):
                break
            obs, *_ = one_leg_env.step(expert.act(obs, q))
    at_hole = {**obs, "contacts": obs["contacts"].copy()}
    at_hole["contacts"][hole, :3] = obs["parts"][leg, :3] - [0.0, 0.0, 0.05]
    open_action = np.concatenate([obs["robot"]["ee_pos"], [1, 0, 0, 0, -1, 0], [-1.0]])

    def grip(pol, o):
        pol.act(o, insert)
        pol.slots[0].queue = deque([open_action.copy()])
        return pol.act(o, insert)[9]

    held = load_qdp("one_leg", dec, None)
    assert grip(held, obs) == 1.0  # 0.15 m above the table, far from the hole: keep it
    assert grip(held, at_hole) == -1.0
    free = load_qdp("one_leg", dec, None, terminal=TerminalConfig(hold_until_at_hole=False))
    assert grip(free, obs) == -1.0


# ----------------------------------------------------- sampling and augmentation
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


def test_a_run_of_an_older_version_resumes_when_new_fields_keep_their_defaults():
    from dataclasses import asdict

    from qdp.policies.qdp.config import DecoderConfig
    from qdp.training.loop import with_new_defaults

    now = json.loads(json.dumps(asdict(DecoderConfig())))
    old = {k: v for k, v in now.items() if k not in ("held_offset_std", "timestep_spacing")}
    assert with_new_defaults(old, DecoderConfig()) == now
    changed = json.loads(json.dumps(asdict(override(DecoderConfig(), held_offset_std=(0.004, 0.003)))))
    assert with_new_defaults(old, DecoderConfig()) != changed


def test_the_runtime_refines_estimates_and_refuses_bad_settings(tiny_policy, one_leg_env):
    from qdp.evaluation.harness import EvalConfig
    from qdp.policies.qdp.refine import RefineConfig

    root, _ = tiny_policy
    dec = {s: root / f"decoder_{s}" for s in ("stabilize", "grasp", "insert", "screw")}
    plain = load_qdp("one_leg", dec, root / "encoder", seed=0)
    refined = load_qdp("one_leg", dec, root / "encoder", seed=0, refine=RefineConfig())
    obs, _ = one_leg_env.reset(seed=0)
    q = Query(Skill.GRASP, one_leg_env.furniture.part_id("leg4"), NO_CONTACT)
    a = refined.act(obs, q)
    assert a.shape == (10,) and np.isfinite(a).all()
    e_plain = plain.estimate([obs], [q])[0]
    e_ref = refined.estimate([obs], [q])[0]
    true = obs["parts"][q.part, :3]
    # the tiny encoder is centimetres off; the fit either corrects it or leaves it alone
    assert np.linalg.norm(e_ref["part_pos"] - true) <= np.linalg.norm(e_plain["part_pos"] - true) + 1e-6
    with pytest.raises(ValueError, match="QDP-A"):
        load_qdp("one_leg", dec, None, refine=RefineConfig())
    with pytest.raises(TypeError, match="RefineConfig"):
        load_qdp("one_leg", dec, root / "encoder", refine="icp")
    with pytest.raises(ValueError, match="unknown pose_refine"):
        EvalConfig(policy="qdp", pose_refine="sam")
    with pytest.raises(ValueError, match="only for policy qdp"):
        EvalConfig(policy="qdp-a", pose_refine="icp")


def test_with_refined_estimates_the_leg_is_let_go_only_with_its_peg_over_the_hole(tiny_policy, one_leg_env):
    """Refined estimates are precise enough to ask what the thread needs (the peg end within 2 mm
    of the hole's axis), and the hold gives way after a while: a leg that caught just outside
    that must not be held for ever."""
    from collections import deque

    from qdp.policies.qdp.refine import RefineConfig

    root, _ = tiny_policy
    dec = {s: root / f"decoder_{s}" for s in ("stabilize", "grasp", "insert", "screw")}
    refined = load_qdp("one_leg", dec, root / "encoder", refine=RefineConfig(),
                       terminal=TerminalConfig(hold_steps_refined=3))
    plain = load_qdp("one_leg", dec, root / "encoder")
    hole = np.array([0.55, 0.05, 0.031])

    def est(dx, tilt=0.0):
        return {"part_pos": hole + [dx, 0.0, 0.05], "part_rot": np.array([tilt, 0.0]), "contact_pos": hole}

    assert refined._at_hole(est(0.0015)) and not refined._at_hole(est(0.003))
    assert plain._at_hole(est(0.003))  # the encoder alone: the leg's origin within 6 mm
    assert not refined._at_hole(est(0.0, tilt=0.05))  # tilted 3 degrees: the peg end 2.8 mm off
    obs, _ = one_leg_env.reset(seed=2)
    leg = one_leg_env.furniture.part_id("leg4")
    insert = Query(Skill.INSERT, leg, 1)
    open_action = np.concatenate([obs["robot"]["ee_pos"], [1, 0, 0, 0, -1, 0], [-1.0]])
    refined.act(obs, insert)  # begins the query (a new query clears the queue)
    grips = []
    for _ in range(5):
        refined.slots[0].queue = deque([open_action.copy(), open_action.copy()])
        grips.append(refined.act(obs, insert)[9])  # the leg is on the table, far from the hole
    assert grips == [1.0, 1.0, 1.0, -1.0, -1.0]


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
