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


class _BlowsUpAtStep2:
    """Test wrapper: kicks a leg absurdly hard on the second step (a diverging simulation)."""

    def __init__(self):
        from qdp.sim.env import AssemblyEnv

        self.env = AssemblyEnv(furniture="one_leg")
        self.n = 0

    def __call__(self):
        import gymnasium as gym

        outer = self

        class W(gym.Wrapper):
            def step(self, action):
                outer.n += 1
                if outer.n == 2:
                    self.env.unwrapped.push_part("leg2", linear_velocity=(1e12, 0.0, 0.0))
                return self.env.step(action)

        return W(self.env)


def _stable_env():
    from qdp.sim.env import AssemblyEnv

    return AssemblyEnv(furniture="one_leg")


def test_a_diverging_worker_ends_its_episode_without_disturbing_the_others():
    import gymnasium as gym

    envs = gym.vector.AsyncVectorEnv(
        [_stable_env, _BlowsUpAtStep2()], context="fork",
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    try:
        envs.reset(seed=[0, 1])
        a = np.stack([rot6d_action([0.45, 0.0, 0.25], R_DOWN, -1)] * 2)
        flags = []
        for _ in range(4):
            obs, r, term, trunc, info = envs.step(a)
            # An ended episode is reset in the same step; its last info is in final_info.
            final = info.get("final_info", {}).get("sim_unstable", [False, False])
            flags.append((bool(info["sim_unstable"][0]), bool(final[1]), bool(term[1])))
        assert flags[1] == (False, True, True)  # worker 1 diverged and ended its episode
        assert not any(f[0] for f in flags)  # worker 0 never noticed
        assert all(np.all(np.isfinite(obs["parts"][k])) for k in range(2))
    finally:
        envs.close()


def test_the_hardcoded_grasp_satisfies_the_grasped_predicate():
    from qdp.assembly.predicates import grasped, inserted
    from qdp.scripted.hardcoded import HardcodedScrewMotion
    from qdp.sim.env import AssemblyEnv

    env = AssemblyEnv(furniture="one_leg", randomness="low")
    obs, _ = env.reset(seed=0, options={"tabletop_in_corner": True})
    spec = env.furniture
    leg, hole = spec.part_id("leg4"), spec.contact_id("hole3")
    motion = HardcodedScrewMotion(spec, leg, hole)
    seen = {"grasped_while_lifting": False, "inserted": False}
    for _ in range(120):
        obs, *_ = env.step(motion.act(obs))
        st = env.scene_state()
        if motion.phase == "carry" and grasped(spec, st, leg):
            seen["grasped_while_lifting"] = True
        if inserted(st, leg, hole):
            seen["inserted"] = True
            break
    assert seen == {"grasped_while_lifting": True, "inserted": True}
    assert not grasped(spec, env.scene_state(), spec.part_id("leg1"))
