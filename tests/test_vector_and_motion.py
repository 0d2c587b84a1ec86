"""Parallel environments, the hard-coded assembly motion and the main job's command."""

import json
import subprocess
import sys

import numpy as np
import pytest

from qdp.sim import make_vector_env
from qdp.sim.env import rot6d_action

R_DOWN = np.diag([1.0, -1.0, -1.0])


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


def test_hardcoded_motion_grasps_inserts_and_screws_a_leg_until_assembled():
    from qdp.evaluation.demo import run_hardcoded_demo

    summary = run_hardcoded_demo("/tmp/qdp-test-demo", seed=0, video=False)
    assert summary["success"], summary
    assert summary["assembled"] == {"leg4": "hole3"}
    assert summary["inserted_at_step"] is not None and summary["inserted_at_step"] < 120
    assert not summary["sim_unstable"]


def test_demo_command_writes_a_video_and_a_summary(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "qdp.cli.main", "demo", "--out", str(out), "--size", "96x72", "--cameras", "front"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["success"]
    import imageio.v2 as imageio

    frames = imageio.mimread(out / "demo.mp4", memtest=False)
    assert len(frames) >= summary["steps"]
    assert frames[0].shape[1] == 96
    assert not list(out.glob("*.partial.mp4"))


def test_demo_command_reports_bad_options_clearly(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "qdp.cli.main", "demo", "--out", str(tmp_path), "--hole", "hole9", "--no-video"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert "hole9" in proc.stderr and "Traceback" not in proc.stderr
