"""BC and DP3: two-step training through the shared loop, reload, and a chunk in the simulator."""

import numpy as np
import pytest
import torch

from qdp.assembly.skills import NO_CONTACT, Query, Skill
from qdp.policies.baselines import presets, train_baseline
from qdp.policies.chunk_policy import ChunkPolicy
from qdp.policies.registry import load_model
from qdp.training.checkpoint import CheckpointError


@pytest.mark.parametrize("kind", ["bc", "dp3"])
def test_baseline_trains_reloads_and_acts(kind, small_store, tmp_path, one_leg_env):
    cfg, tcfg = presets(kind)["tiny"]
    res = train_baseline(kind, small_store, tmp_path / kind, cfg, tcfg, progress=False)
    assert res.steps == 2 and np.isfinite(res.final_train["loss"])
    model = load_model(tmp_path / kind, kind)
    pts, agent = torch.rand(2, cfg.n_points, 3), torch.rand(2, cfg.n_obs_steps, 14)
    g = lambda: torch.Generator().manual_seed(0)
    a = model.predict(pts, agent, generator=g())
    assert a.shape == (2, cfg.horizon, 10)
    assert torch.equal(a, load_model(tmp_path / kind).predict(pts, agent, generator=g()))
    with pytest.raises(ValueError, match="agent state must be"):
        model.predict(pts, agent[:, :, :5])
    with pytest.raises(CheckpointError, match="expected a 'qdp-encoder'"):
        load_model(tmp_path / kind, "qdp-encoder")
    pol = ChunkPolicy("one_leg", model)  # learned termination (the default)
    obs, _ = one_leg_env.reset(seed=0)
    q = Query(Skill.STABILIZE, 0, NO_CONTACT)
    for _ in range(3):
        act = pol.act(obs, q)
        assert act.shape == (10,) and np.all(np.isfinite(act))
        obs, *_ = one_leg_env.step(act)
    assert len(pol.slots[0]["queue"]) == cfg.n_action_steps - 3


# ------------------------------------------------------------------ progress, relative actions, termination
def test_progress_targets_run_from_zero_to_one_over_each_demonstrated_skill(small_store):
    from qdp.data.store import DemoStore
    from qdp.perception.synthetic import SyntheticCloud
    from qdp.policies.cloud_data import CloudChunkDataset

    store = DemoStore(small_store)
    ds = CloudChunkDataset(store, SyntheticCloud("one_leg", n_points=64), horizon=4, n_obs_steps=2, n_action_steps=3)
    p = ds.progress
    assert p.dtype == np.float32 and p.min() == 0.0 and p.max() == 1.0
    # windows are made segment by segment in time order: progress only falls where a new segment begins
    drops = np.flatnonzero(np.diff(p) < 0)
    assert np.all(p[drops + 1] == 0.0)
    # every skill of both episodes starts at 0 and reaches 1
    assert (p == 0.0).sum() >= 2 * 4 and (p == 1.0).sum() >= 2 * 4
    assert ds[0]["progress"] == p[0]


def test_relative_actions_are_offsets_from_the_last_observed_end_effector_and_invert(small_store):
    from qdp.perception.synthetic import SyntheticCloud
    from qdp.policies.cloud_data import CloudChunkDataset, relative_actions

    comp = SyntheticCloud("one_leg", n_points=64)
    raw = CloudChunkDataset(small_store, comp, horizon=4, n_obs_steps=2, n_action_steps=3)
    rel = CloudChunkDataset(small_store, comp, horizon=4, n_obs_steps=2, n_action_steps=3, relative=True)
    np.testing.assert_allclose(rel.action[..., :3], raw.action[..., :3] - raw.agent[:, -1, None, :3], atol=1e-6)
    np.testing.assert_array_equal(rel.action[..., 3:], raw.action[..., 3:])
    assert np.abs(rel.action[..., :3]).max() < 0.3  # centimetres from the hand, not workspace coordinates
    back = relative_actions(torch.from_numpy(rel.action), torch.from_numpy(rel.agent), +1.0)
    np.testing.assert_allclose(back.numpy(), raw.action, atol=1e-6)


@pytest.mark.parametrize("kind", ["bc", "dp3"])
def test_a_relative_baseline_predicts_absolute_targets_near_the_hand(kind, small_store, tmp_path):
    from dataclasses import replace

    cfg, tcfg = presets(kind)["tiny"]
    cfg = replace(cfg, relative=True)
    train_baseline(kind, small_store, tmp_path / kind, cfg, tcfg, progress=False)
    model = load_model(tmp_path / kind, kind)
    assert model.cfg.relative
    pts = torch.rand(2, cfg.n_points, 3)
    agent = torch.zeros(2, cfg.n_obs_steps, 14)
    agent[0, :, :3] = torch.tensor([0.5, 0.0, 0.1])
    agent[1, :, :3] = torch.tensor([0.5, 0.2, 0.1])
    a, prog = model.predict(pts, agent, generator=torch.Generator().manual_seed(0), with_progress=True)
    assert prog.shape == (2,) and bool(((prog >= 0) & (prog <= 1)).all())
    # the chunk moves with the hand: the same relative offsets around two hand positions 0.2 m apart
    assert float((a[1, :, 1] - a[0, :, 1]).mean()) == pytest.approx(0.2, abs=0.15)


class _FixedProgressModel(torch.nn.Module):
    """A model stub: a constant chunk and a progress set by the test."""

    kind = "dp3"

    def __init__(self, progress: float, progress_weight: float = 0.1):
        super().__init__()
        from qdp.policies.dp3.modeling import Dp3Config

        self.cfg = Dp3Config(n_points=32, horizon=4, n_obs_steps=2, n_action_steps=3, progress_weight=progress_weight)
        self.progress = progress

    def predict(self, points, agent, generator=None, with_progress=False):
        chunk = torch.zeros(points.shape[0], self.cfg.horizon, 10)
        chunk[..., :3] = agent[:, -1, None, :3]
        chunk[..., 3] = chunk[..., 7] = 1.0
        prog = torch.full((points.shape[0],), self.progress)
        return (chunk, prog) if with_progress else chunk


def test_learned_termination_ends_a_skill_after_the_chunk_that_predicted_its_end(one_leg_env):
    obs, _ = one_leg_env.reset(seed=0)
    q = Query(Skill.STABILIZE, 0, NO_CONTACT)
    ending = ChunkPolicy("one_leg", _FixedProgressModel(0.99))
    assert not ending.done(obs, q)  # nothing predicted for this query yet
    ending.act(obs, q)  # a chunk of 3 actions predicted, 2 left
    assert not ending.done(obs, q)
    ending.act(obs, q)
    ending.act(obs, q)
    assert ending.done(obs, q)  # chunk executed and its progress was past 0.97
    going_on = ChunkPolicy("one_leg", _FixedProgressModel(0.5))
    for _ in range(3):
        going_on.act(obs, q)
    assert not going_on.done(obs, q)
    # learned termination never reads the simulator: the same verdicts without the part poses
    rig_like = {k: v for k, v in obs.items() if k != "parts"}
    assert ending.done(rig_like, q) and not going_on.done(rig_like, q)
    # a new query starts over
    assert not ending.done(obs, Query(Skill.GRASP, 4, NO_CONTACT))


def test_privileged_termination_is_refused_where_a_rig_has_no_simulator(one_leg_env):
    from qdp.evaluation.harness import EvalConfig
    from qdp.evaluation.policies import PolicyChoice

    obs, _ = one_leg_env.reset(seed=0)
    q = Query(Skill.STABILIZE, 0, NO_CONTACT)
    oracle = ChunkPolicy("one_leg", _FixedProgressModel(0.0), termination="privileged")
    oracle.act(obs, q)
    assert oracle.done(obs, q) in (True, False)
    with pytest.raises(ValueError, match="rig observation"):
        oracle.done({k: v for k, v in obs.items() if k != "parts"}, q)
    with pytest.raises(ValueError, match="rendered"):
        PolicyChoice("dp3", "runs/x", cloud="rendered", termination="privileged")
    with pytest.raises(ValueError, match="use learned"):
        EvalConfig(policy="dp3", policy_dir="runs/x", cloud="rendered", termination="privileged")
    with pytest.raises(ValueError, match="not qdp"):
        EvalConfig(policy="qdp", termination="learned")
    with pytest.raises(ValueError, match="unknown termination"):
        ChunkPolicy("one_leg", _FixedProgressModel(0.0), termination="oracle")
    with pytest.raises(ValueError, match="without a progress head"):
        ChunkPolicy("one_leg", _FixedProgressModel(0.0, progress_weight=0.0))


def test_in_hand_offset_moves_the_held_part_in_the_cloud_and_the_chunk_the_other_way(small_store):
    from qdp.perception.synthetic import SyntheticCloud
    from qdp.policies.cloud_data import CloudChunkDataset

    comp = SyntheticCloud("one_leg", n_points=256)
    kw = dict(horizon=4, n_obs_steps=2, n_action_steps=3)
    plain = CloudChunkDataset(small_store, comp, **kw)
    held = CloudChunkDataset(small_store, comp, held_offset=(0.004, 0.003, 0.012, 1.0), **kw)
    assert held.can_shift.any() and not held.can_shift.all()
    i = int(np.flatnonzero(held.can_shift)[0])
    j = int(np.flatnonzero(~held.can_shift)[0])
    rng = np.random.default_rng(0)
    d = held._held_shift(i, rng)
    assert d is not None and 0 < np.linalg.norm(d) <= 0.012
    assert held._held_shift(j, rng) is None  # not an insert window with the gripper closed
    item, ref = held[i], plain[i]
    shift = ref["action"][:, :3] - item["action"][:, :3]
    assert np.allclose(shift, shift[0], atol=1e-6) and 0 < np.linalg.norm(shift[0]) <= 0.012 + 1e-6
    np.testing.assert_array_equal(item["action"][:, 3:], ref["action"][:, 3:])
    np.testing.assert_array_equal(held[j]["action"], plain[j]["action"])
    # the cloud: with the same draws, exactly the held part's points move, by d
    a = held.cloud(i, np.random.default_rng(1), d)
    b = held.cloud(i, np.random.default_rng(1), None)
    moved = np.abs(a - b).max(axis=1) > 1e-7
    assert 0 < moved.sum() < len(a) // 2
    np.testing.assert_allclose(a[moved] - b[moved], np.broadcast_to(d, (moved.sum(), 3)), atol=1e-5)


def test_a_baseline_saved_before_the_progress_head_loads_without_one_and_needs_the_oracle(small_store, tmp_path):
    import json

    cfg, tcfg = presets("bc")["tiny"]
    from dataclasses import replace

    train_baseline("bc", small_store, tmp_path / "bc", replace(cfg, progress_weight=0.0), tcfg, progress=False)
    meta_path = tmp_path / "bc" / "model" / "meta.json"
    meta = json.loads(meta_path.read_text())
    del meta["config"]["progress_weight"]  # as written before the head existed
    meta_path.write_text(json.dumps(meta))
    model = load_model(tmp_path / "bc", "bc")
    assert model.progress_head is None and model.cfg.progress_weight == 0.0
    with pytest.raises(ValueError, match="without a progress head"):
        ChunkPolicy("one_leg", model)
    ChunkPolicy("one_leg", model, termination="privileged")


def test_a_baseline_can_train_on_one_skills_windows(small_store, tmp_path):
    from qdp.training.checkpoint import read_meta

    cfg, tcfg = presets("bc")["tiny"]
    train_baseline("bc", small_store, tmp_path / "bc", cfg, tcfg, progress=False, skills=["grasp"])
    assert read_meta(tmp_path / "bc" / "model", "bc")["skills"] == ["grasp"]
    with pytest.raises(ValueError):
        train_baseline("bc", small_store, tmp_path / "bad", cfg, tcfg, progress=False, skills=["polish"])


def test_a_skill_uses_its_own_model_where_there_is_one(one_leg_env, tmp_path):
    from qdp.evaluation.policies import baseline_model_names

    obs, _ = one_leg_env.reset(seed=0)
    shared, grasp = _FixedProgressModel(0.1), _FixedProgressModel(0.95)
    st, gr = Query(Skill.STABILIZE, 0, NO_CONTACT), Query(Skill.GRASP, 4, NO_CONTACT)
    pol2 = ChunkPolicy("one_leg", {**{s: shared for s in Skill}, Skill.GRASP: grasp}, n_envs=2)
    pol2.act_batch([obs, obs], [st, gr], [0, 1])  # a batch that mixes skills: one predict per model
    assert pol2.slots[0]["progress"] == pytest.approx(0.1) and pol2.slots[1]["progress"] == pytest.approx(0.95)
    with pytest.raises(ValueError, match="no model for the skills"):
        ChunkPolicy("one_leg", {Skill.GRASP: grasp})
    other = _FixedProgressModel(0.5)
    other.cfg.n_points = 64
    with pytest.raises(ValueError, match="must share the cloud"):
        ChunkPolicy("one_leg", {**{s: shared for s in Skill}, Skill.SCREW: other})
    # the folders: <kind>/ for every skill, <kind>_<skill>/ instead of it for that skill
    (tmp_path / "dp3").mkdir()
    assert baseline_model_names(tmp_path, "dp3") == ["dp3"]
    (tmp_path / "dp3_grasp").mkdir()
    assert baseline_model_names(tmp_path, "dp3") == ["dp3", "dp3_grasp"]
    for s in ("stabilize", "insert", "screw"):
        (tmp_path / f"dp3_{s}").mkdir()
    (tmp_path / "dp3").rmdir()
    assert sorted(baseline_model_names(tmp_path, "dp3")) == ["dp3_grasp", "dp3_insert", "dp3_screw", "dp3_stabilize"]
