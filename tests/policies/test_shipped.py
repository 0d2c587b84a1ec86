"""The trained `cpu` checkpoints shipped in checkpoints/: intact, loadable, and they act."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from qdp.assembly.skills import NO_CONTACT, Query, Skill

ROOT = Path(__file__).resolve().parents[2] / "checkpoints" / "qdp_cpu_square_table"
SKILLS = ("stabilize", "grasp", "insert", "screw")


def test_manifest_matches_the_shipped_weights():
    manifest = json.loads((ROOT / "manifest.json").read_text())
    assert set(manifest["models"]) == {"encoder", *(f"decoder_{s}" for s in SKILLS)}
    for name, m in manifest["models"].items():
        data = (ROOT / name / "model.safetensors").read_bytes()
        assert hashlib.sha256(data).hexdigest() == m["sha256"], name
        assert "qdp train" in m["command"]


@pytest.mark.slow
def test_shipped_low_level_runs_a_stabilize_chunk_in_the_simulator(one_leg_env):
    """Two chunks of the shipped stabilize decoder move the hand as the expert does from the same
    reset (they agree to about 4 mm; a policy that stands still or heads elsewhere is 20+ cm off)."""
    from qdp.expert.policy import ExpertPolicy
    from qdp.policies.qdp.runtime import load_qdp

    spec = one_leg_env.furniture
    top = spec.part_id(spec.base)
    q = Query(Skill.STABILIZE, top, NO_CONTACT)

    def run(pol):
        obs, _ = one_leg_env.reset(seed=3)
        start = obs["robot"]["ee_pos"].copy()
        for _ in range(16):
            a = pol.act(obs, q)
            assert a.shape == (10,) and np.all(np.isfinite(a))
            obs, *_ = one_leg_env.step(a)
        return obs, start

    expert_obs, _ = run(ExpertPolicy(spec, seed=0))
    pol = load_qdp("one_leg", {s: ROOT / f"decoder_{s}" for s in SKILLS}, ROOT / "encoder")
    obs, start = run(pol)
    est = pol.slots[0].last
    # the encoder sees the tabletop where it is (within a few centimetres after a few steps)
    assert np.linalg.norm(est["part_pos"] - obs["parts"][top, :3]) < 0.03
    # the hand went down to the tabletop (from about 29 cm away to under 10 cm), along the expert's path
    assert np.linalg.norm(start - obs["parts"][top, :3]) > 0.2
    assert np.linalg.norm(obs["robot"]["ee_pos"] - obs["parts"][top, :3]) < 0.1
    assert np.linalg.norm(obs["robot"]["ee_pos"] - expert_obs["robot"]["ee_pos"]) < 0.02
