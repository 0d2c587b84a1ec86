"""The deployable path: the policy sees a rig observation (proprioception + time-stamped depth
frames), never the simulator; bad frames stop the episode safely."""

import numpy as np
import pytest

from qdp.assembly.skills import Skill
from qdp.assembly.transforms import rot6d_action
from qdp.evaluation.deployable import (PROPRIOCEPTION, RigObserver, SimCameras, check_cloud, cloud_source,
                                       observer_factory, rig_pipeline)
from qdp.perception.frames import RIG_KEYS, FrameError, FrameSet, RigCloud, check_frames
from qdp.perception.fusion import RGBDFrame
from qdp.policies.qdp.runtime import TerminalConfig, load_qdp
from qdp.rollout.runner import default_setup, run_lockstep, run_task

TIMEOUTS = {Skill.STABILIZE: 3, Skill.GRASP: 3, Skill.INSERT: 3, Skill.SCREW: 3}
LONGER = {s: 8 for s in TIMEOUTS}  # a stale frame is refused after DEFAULT_MAX_AGE_S: three 0.1 s steps


class _Tripwire:
    """Stands in for the simulator while the policy runs: any use of it fails the test."""

    def __getattr__(self, name):
        raise AssertionError(f"the policy reached the simulator (sim.{name}) inside the loop")


class _Guarded:
    """A policy whose calls run with the environments' simulators replaced by a tripwire, recording
    what each call was shown."""

    def __init__(self, policy, envs):
        self.policy, self.envs, self.seen = policy, envs, []

    def _armed(self, fn, *a):
        saved = [env.unwrapped.__dict__["sim"] for env in self.envs]
        for env in self.envs:
            env.unwrapped.__dict__["sim"] = _Tripwire()
        try:
            return fn(*a)
        finally:
            for env, sim in zip(self.envs, saved):
                env.unwrapped.__dict__["sim"] = sim

    def done(self, obs, query, env=0):
        self.seen.append(obs)
        return self._armed(self.policy.done, obs, query, env)

    def act_batch(self, obs_list, queries, envs=None):
        self.seen.extend(obs_list)
        return self._armed(self.policy.act_batch, obs_list, queries, envs)

    def record_truth(self, obs_list, queries, envs=None):  # diagnostics: shown the truth, after acting
        return self.policy.record_truth(obs_list, queries, envs)

    def skill_diagnostics(self, env=0):
        return self.policy.skill_diagnostics(env)

    def __getattr__(self, name):
        return getattr(self.policy, name)


def _rig_policy(root, n_envs=1):
    dec = {s: root / f"decoder_{s}" for s in ("stabilize", "grasp", "insert", "screw")}
    pol = load_qdp("one_leg", dec, root / "encoder", terminal=TerminalConfig(timeouts=TIMEOUTS), n_envs=n_envs)
    cfg = pol.encoder.cfg
    pol.cloud_source = cloud_source("rendered", pol.spec, cfg.n_points, cfg.table)
    return pol


def _make_env(size=(120, 160)):
    from qdp.sim.env import AssemblyEnv

    return AssemblyEnv(furniture="one_leg", image_size=size)


def test_a_whole_episode_runs_on_the_rig_observation_without_touching_the_simulator(tiny_policy):
    """Every skill of an episode runs on frames alone: the policy is shown only RIG_KEYS and
    proprioception, and any use of the simulator inside its calls would fail."""
    root, _ = tiny_policy
    env = _make_env()
    guard = _Guarded(_rig_policy(root), [env])
    obs, queries, order = default_setup(env, 0)
    guard.reset_env(0, 0)
    res, _ = run_task(env, guard, queries, seed=0, order=order, obs=obs, skill_timeouts=TIMEOUTS,
                      stop_on_failure=False, observer=RigObserver(SimCameras(env)))
    seen = guard.seen
    assert res.safe_stop is None
    assert [o.skill for o in res.outcomes] == ["stabilize", "grasp", "insert", "screw"]
    assert res.steps == 4 * 3
    assert seen and all(set(o) <= RIG_KEYS for o in seen)
    assert all(set(o["robot"]) <= set(PROPRIOCEPTION) for o in seen)
    assert all(isinstance(o["frames"], FrameSet) and all(f.segmentation is None and f.rgb is None
                                                         for f in o["frames"].frames) for o in seen)
    # the judge and the diagnostics still saw the truth: the estimation errors are recorded
    assert all(o.est_error_mm is not None and o.est_error_mm["part_pos"] > 0 for o in res.outcomes)
    env.close()


class _GuardedChunk(_Guarded):
    """:class:`_Guarded` for a baseline, which has no estimates to diagnose."""

    def __getattribute__(self, name):
        if name in ("record_truth", "skill_diagnostics"):
            raise AttributeError(name)
        return super().__getattribute__(name)


@pytest.mark.parametrize("kind", ["bc", "dp3"])
def test_a_baseline_runs_and_ends_its_skills_on_the_rig_observation_alone(kind, small_store, tmp_path):
    """BC and DP3 on the deployable path: the cloud from the frames, the learned termination, and
    no use of the simulator inside any call (the privileged predicate would need it)."""
    from qdp.policies.baselines import presets, train_baseline
    from qdp.policies.chunk_policy import ChunkPolicy
    from qdp.policies.registry import load_model

    cfg, tcfg = presets(kind)["tiny"]
    train_baseline(kind, small_store, tmp_path / kind, cfg, tcfg, progress=False)
    model = load_model(tmp_path / kind, kind)
    from qdp.assembly.furniture import get_furniture

    rig = cloud_source("rendered", get_furniture("one_leg"), cfg.n_points, cfg.table)
    pol = ChunkPolicy("one_leg", model, rig, timeouts=TIMEOUTS)
    env = _make_env()
    guard = _GuardedChunk(pol, [env])
    obs, queries, order = default_setup(env, 0)
    res, _ = run_task(env, guard, queries, seed=0, order=order, obs=obs, skill_timeouts=TIMEOUTS,
                      stop_on_failure=False, observer=RigObserver(SimCameras(env)))
    assert res.safe_stop is None
    assert [o.skill for o in res.outcomes] == ["stabilize", "grasp", "insert", "screw"]
    assert guard.seen and all(set(o) <= RIG_KEYS for o in guard.seen)
    assert all(o.est_error_mm is None for o in res.outcomes)
    env.close()


class _BrokenRig:
    """A frame source that goes wrong after ``after`` good reads, in one of several ways."""

    def __init__(self, env, fault, after=1):
        self.cams = SimCameras(env)
        self.cameras, self.clock = self.cams.cameras, self.cams.clock
        self.fault, self.after, self.n, self.frozen = fault, after, 0, None

    def read(self):
        fs = self.cams.read()
        self.n += 1
        if self.n <= self.after:
            self.frozen = fs
            return fs
        if self.fault == "stale":  # the camera keeps returning its last frame
            return self.frozen
        frames = list(fs.frames)
        if self.fault == "missing":
            frames = frames[1:]
            return FrameSet(tuple(frames), fs.stamps[1:], fs.seq)
        f = frames[0]
        if self.fault == "no_depth":
            frames[0] = RGBDFrame(np.zeros_like(f.depth), f.intrinsics, f.cam_to_world, name=f.name)
        elif self.fault == "calibration":  # intrinsics of the half-resolution stream on this image
            K = f.intrinsics.copy()
            K[:2] /= 2
            frames[0] = RGBDFrame(f.depth, K, f.cam_to_world, name=f.name)
        return FrameSet(tuple(frames), fs.stamps, fs.seq)


@pytest.mark.parametrize("fault, says", [("stale", "stopped delivering"), ("missing", "delivered no frame"),
                                         ("no_depth", "no valid depth"), ("calibration", "does not match")])
def test_a_bad_camera_stops_the_episode_safely(tiny_policy, fault, says):
    """A stale or missing camera, a frame without valid depth, or a calibration of another image
    size ends the episode with a safe stop and its reason; nothing is acted on after it."""
    root, _ = tiny_policy
    envs, steps_after = [], []

    def make_env():
        envs.append(_make_env())
        return envs[-1]

    def on_step(slot, env, seed, query, obs, action):
        steps_after.append(float(obs["time"]) if "time" in obs else None)

    rigs = []

    def make_observer(env):
        rigs.append(_BrokenRig(env, fault))
        return RigObserver(rigs[-1])

    (res,) = run_lockstep(make_env, lambda n: _rig_policy(root, n), [0], n_envs=1, skill_timeouts=LONGER,
                          progress=False, make_observer=make_observer, on_step=on_step)
    assert res.safe_stop is not None and says in res.safe_stop
    assert not res.success and res.outcomes[-1].cause == "safe_stop" and not res.outcomes[-1].success
    assert "safe_stop" in res.as_dict()
    # frames are read once per observation; the first bad read stops before anything acts on it:
    # one step on the first (good) frames, or three 0.1 s steps while the frozen frame is fresh
    assert res.steps == len(steps_after) == (3 if fault == "stale" else 1)
    assert rigs[0].n == res.steps + 1
    for env in envs:
        env.close()


def test_check_frames_and_rig_cloud_refuse_bad_frames_with_a_clear_message(one_leg_env):
    one_leg_env.reset(seed=0)
    cams = SimCameras(one_leg_env)
    fs = cams.read()
    now = cams.clock()
    check_frames(fs, now)
    with pytest.raises(FrameError, match="0.500 s old"):
        check_frames(fs, now + 0.5)
    with pytest.raises(FrameError, match="in the future"):
        check_frames(fs, now - 0.1)
    with pytest.raises(FrameError, match="delivered no frame"):
        check_frames(fs, now, cameras=("front", "nowhere"))
    with pytest.raises(FrameError, match="expected a FrameSet"):
        check_frames({"front": fs.frames[0]}, now)
    rig = RigCloud(rig_pipeline(256, table=False), 256)
    with pytest.raises(FrameError, match="needs 'frames'"):
        rig.cloud({"robot": {}})
    labelled = FrameSet(tuple(RGBDFrame(f.depth, f.intrinsics, f.cam_to_world, segmentation=np.zeros(f.depth.shape, int),
                                        name=f.name) for f in fs.frames), fs.stamps)
    with pytest.raises(FrameError, match="segmentation labels"):
        rig.cloud({"frames": labelled, "time": now})
    far = FrameSet(tuple(RGBDFrame(np.full_like(f.depth, 9.0), f.intrinsics, f.cam_to_world, name=f.name)
                         for f in fs.frames), fs.stamps)
    with pytest.raises(FrameError, match="no usable cloud"):  # every point outside the workspace
        rig.cloud({"frames": far, "time": now})
    pc = rig.cloud({"frames": fs, "time": now})
    assert pc.points.shape == (256, 3) and np.all(np.isfinite(pc.points))
    with pytest.raises(ValueError, match="unknown cloud source 'real'"):
        check_cloud("real")
    assert observer_factory("synthetic") is None


def test_sim_cameras_render_depth_only_stamped_with_simulated_time(one_leg_env):
    one_leg_env.reset(seed=0)
    cams = SimCameras(one_leg_env)
    a = cams.read()
    one_leg_env.step(rot6d_action([0.45, 0.0, 0.3], np.diag([1.0, -1.0, -1.0]), -1))
    b = cams.read()
    assert b.seq == a.seq + 1 and b.stamps[0] > a.stamps[0] == 0.0
    assert a.names == ("front", "rear", "left", "right")
    assert all(f.rgb is None and f.segmentation is None for f in a.frames)
    with pytest.raises(ValueError, match="unknown cameras"):
        SimCameras(one_leg_env, cameras=("ceiling",))


def test_the_rig_cuts_its_calibrated_fixture_out_for_a_model_that_never_saw_it(one_leg_env):
    """A model trained without the table sees neither the plane nor the corner fixture's walls;
    one trained with it keeps both."""
    from qdp.perception.realrig import PipelineConfig, crop_mask, filtered_cloud
    from qdp.perception.rendered import fixture_boxes

    one_leg_env.reset(seed=0)
    cams = SimCameras(one_leg_env)
    frames = list(cams.read().frames)
    boxes = fixture_boxes(margin=0.0)
    inside = lambda pts: sum(int(crop_mask(pts, lo, hi).sum()) for lo, hi in boxes)  # noqa: E731
    with_table = filtered_cloud(frames, rig_pipeline(1024, table=True))
    without, stats = filtered_cloud(frames, rig_pipeline(1024, table=False), return_stats=True)
    assert inside(with_table.points) > 50  # the fixture is in view
    assert inside(without.points) == 0 and stats["excluded"] > 50
    with pytest.raises(ValueError, match="exclude_boxes"):
        PipelineConfig(crop_min=(0, 0, 0), crop_max=(1, 1, 1), exclude_boxes=[((0, 0, 0), (0, 1, 1))])
    cfg = rig_pipeline(256, table=False)
    import json

    assert PipelineConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))).exclude_boxes == cfg.exclude_boxes
