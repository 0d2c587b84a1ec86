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
    pol = ChunkPolicy("one_leg", model)
    obs, _ = one_leg_env.reset(seed=0)
    q = Query(Skill.STABILIZE, 0, NO_CONTACT)
    for _ in range(3):
        act = pol.act(obs, q)
        assert act.shape == (10,) and np.all(np.isfinite(act))
        obs, *_ = one_leg_env.step(act)
    assert len(pol.slots[0]["queue"]) == cfg.n_action_steps - 3
