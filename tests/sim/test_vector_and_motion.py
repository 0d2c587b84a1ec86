"""Parallel environments, the hard-coded assembly motion and the main job's command."""

import json
import subprocess
import sys

import numpy as np
import pytest

from qdp.sim import make_vector_env
from qdp.assembly.transforms import rot6d_action

R_DOWN = np.diag([1.0, -1.0, -1.0])


@pytest.mark.slow
def test_environments_step_in_parallel_subprocesses():
    envs = make_vector_env(2, furniture="one_leg", randomness="low")
    try:
        obs, info = envs.reset(seed=[0, 1])
        assert obs["parts"].shape == (2, 5, 7)
        assert not np.array_equal(obs["parts"][0], obs["parts"][1])  # different seeds
        a = np.stack([rot6d_action([0.45, 0.0, 0.25], R_DOWN, -1)] * 2)
        for _ in range(3):
            obs, r, term, trunc, info = envs.step(a)
        assert obs["robot"]["ee_pos"].shape == (2, 3)
        assert not np.any(info["sim_unstable"])
    finally:
        envs.close()


def test_vector_env_rejects_zero_workers():
    with pytest.raises(ValueError, match="at least 1"):
        make_vector_env(0)


@pytest.mark.slow
def test_demo_command_runs_the_hierarchy_and_writes_a_video_and_a_summary(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "qdp.cli.main", "demo", "--out", str(out), "--tasks", "one_leg", "--low-level", "expert",
         "--size", "160x120", "--video-every", "20"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    task = summary["tasks"]["one_leg"]
    assert task["success_rate"] == 1.0 and task["legs_assembled"] == [1]
    assert {s: v["successes"] for s, v in task["per_skill"].items()} == {"stabilize": 1, "grasp": 1, "insert": 1, "screw": 1}
    import imageio.v2 as imageio

    frames = imageio.mimread(out / "one_leg_ep0.mp4", memtest=False)
    assert len(frames) > 20 and frames[0].shape[1] == 160 + 256
    assert not list(out.glob("*.partial.mp4"))
    assert "one_leg seed 0: success" in proc.stdout
