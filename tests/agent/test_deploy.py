"""The deployment loop on the simulator's arm and rig: every safety rule triggered, the log, the replay.

The loop's collaborators are real where it matters — the simulator behind :class:`SimArm` and
:class:`SimRig`, the safety filter, the log — and scripted where a rule must be provoked (a
policy that commands outside the box or raises, a camera that freezes). One slow test runs the
shipped QDP models and the planner on the rig path with the simulator's truth behind a tripwire.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

from qdp.agent.deploy import DeployConfig, Deployment, sim_judge
from qdp.assembly.skills import Query, Skill
from qdp.assembly.transforms import mat_from_rot6d, quat_to_mat, rot6d_action
from qdp.expert.policy import ExpertPolicy
from qdp.perception.frames import FrameSet
from qdp.robot.log import DeployLog, read_log, summarize_log
from qdp.robot.safety import SafetyConfig
from qdp.robot.sim import SimArm, SimRig
from qdp.rollout.runner import run_task
from qdp.sim.env import AssemblyEnv


@dataclass
class _Step:
    image: bytes | None = None
    facts: dict | None = None
    parsed: dict | None = None
    rejected: tuple = ()
    errors: tuple = ()


class ScriptedPlanner:
    """The planner contract with a fixed list of queries (then done)."""

    def __init__(self, spec, queries):
        self.spec, self.queries, self.steps, self.tracked = spec, list(queries), [], 0

    def reset(self, frame, obs):
        assert set(obs) == {"robot", "time", "frames", "stabilize_target"}
        self.steps.append(_Step(facts={}))

    def next_query(self, frame, obs):
        self.steps.append(_Step(facts={}, parsed={"reasoning": "scripted"}))
        return self.queries.pop(0) if self.queries else None

    def track(self, frame, obs):
        self.tracked += 1


class ScriptedPolicy:
    """A low level: ``action(k, obs)`` at skill step ``k``; done after ``n`` steps."""

    def __init__(self, action, n=10, estimate=None):
        self.action, self.n, self.k, self.estimate, self.seen = action, n, 0, estimate, []

    def reset(self, seed=None, keep_tracks=False):
        self.k = 0

    def act(self, obs, query):
        self.seen.append(sorted(obs))
        a = self.action(self.k, obs)
        self.k += 1
        return a

    def done(self, obs, query):
        return self.k >= self.n

    def last_estimate(self, env=0):
        return self.estimate


def _hold(obs, dz=0.0, grip=-1.0):
    r = obs["robot"]
    return rot6d_action(np.asarray(r["ee_pos"]) + [0, 0, dz], quat_to_mat(r["ee_quat"]), grip)


@pytest.fixture(scope="module")
def sim():
    env = AssemblyEnv(furniture="one_leg", randomness="low", max_episode_steps=10**7)
    yield env
    env.close()


def _deployment(env, policy, queries, seed=0, rig=None, safety=None, config=None, log=None):
    arm = SimArm(env)
    arm.reset(seed)
    rig = rig or SimRig(env)
    target = SimRig(env).sim_calibration().stabilize_target
    return arm, Deployment(arm, rig, ScriptedPlanner(env.furniture, queries), policy, target, safety or SafetyConfig(),
                           config or DeployConfig(clear_view=False), log=log, judge=sim_judge(arm, env.furniture))


STAB = Query(Skill.STABILIZE, 0, -1)


def test_a_plain_run_ends_when_the_planner_is_done_and_logs_every_step(sim, tmp_path):
    log = DeployLog(tmp_path / "log", {"test": True}, frames_every=2)
    pol = ScriptedPolicy(lambda k, o: _hold(o, 0.01), n=6)
    arm, dep = _deployment(sim, pol, [STAB], log=log)
    rec = dep.run(0)
    assert rec.outcome == "planner_done" and rec.steps == 6 and rec.stop_reason is None
    assert [q["name"] for q in rec.queries] == ["stabilize tabletop"]
    assert rec.judge is not None and "task_success" in rec.judge  # the simulator's verdict, for the record only
    assert all(keys == ["frames", "robot", "stabilize_target", "time"] for keys in pol.seen)
    assert arm.state().tool_pos[2] > 0.3 + 0.04  # it moved: six steps of 1 cm up
    meta, events = read_log(tmp_path / "log")
    assert meta["status"] == "finished" and meta["summary"]["outcome"] == "planner_done"
    kinds = [e["type"] for e in events]
    assert kinds[0] == "start" and kinds[-1] == "end" and kinds.count("step") == 6 and "skill_end" in kinds
    s = summarize_log(tmp_path / "log")
    assert s["steps"] == 6 and s["frames_files"] == 3 and s["step_wall_s"]["median"] > 0
    with np.load(next((tmp_path / "log" / "frames").glob("*.npz"))) as z:
        assert z["depth_front"].dtype == np.uint16 and z["depth_front"].shape == (240, 320)


def test_targets_outside_the_workspace_are_clipped_and_reported(sim):
    pol = ScriptedPolicy(lambda k, o: rot6d_action([1.5, 0.0, 0.3], quat_to_mat(o["robot"]["ee_quat"]), -1.0), n=4)
    arm, dep = _deployment(sim, pol, [STAB], safety=SafetyConfig(workspace_max=(0.6, 0.45, 0.5), max_speed=10.0))
    rec = dep.run(0)
    assert rec.safety["workspace"] == 4 and rec.outcome == "planner_done"
    assert arm._target.pos[0] == pytest.approx(0.6)  # what reached the arm


def test_the_commanded_step_is_limited(sim):
    pol = ScriptedPolicy(lambda k, o: _hold(o, 0.2), n=3)
    arm, dep = _deployment(sim, pol, [STAB], safety=SafetyConfig(max_speed=0.05))  # 5 mm per period
    z0 = arm.state().tool_pos[2]
    rec = dep.run(0)
    assert rec.safety["step"] == 3
    assert arm.state().tool_pos[2] - z0 < 3 * 0.005 + 1e-3


class FreezingRig:
    """A rig whose cameras stop after ``n`` reads (the last frames, old stamps), or lose one camera."""

    def __init__(self, rig, n, drop=None):
        self.rig, self.n, self.drop, self.reads, self.last = rig, n, drop, 0, None
        self.cameras = rig.cameras

    def clock(self):
        return self.rig.clock()

    def planner_frame(self, name, rgb=True):
        return self.rig.planner_frame(name, rgb)

    def read(self):
        self.reads += 1
        if self.reads <= self.n or self.last is None:
            self.last = self.rig.read()
            return self.last
        if self.drop:
            keep = [i for i, f in enumerate(self.last.frames) if f.name != self.drop]
            return FrameSet(tuple(self.last.frames[i] for i in keep), tuple(self.last.stamps[i] for i in keep))
        return self.last


def _grasped(env):
    """The scripted expert grasps one_leg's leg: the arm holds a part."""
    spec = env.furniture
    obs, _ = env.reset(seed=3)
    leg = spec.part_id(spec.targets[0])
    res, obs = run_task(env, ExpertPolicy(spec, noise=False), [Query(Skill.GRASP, leg, -1)], seed=3, order=[], obs=obs)
    assert res.outcomes[0].success, "the expert's grasp (test set-up) failed"
    return obs, leg


def test_a_camera_that_stops_stops_the_arm_and_the_held_leg_stays_in_the_hand(sim):
    obs, leg = _grasped(sim)
    arm = SimArm(sim)
    arm.attach(obs, grip=1.0)
    rig = FreezingRig(SimRig(sim), n=4)
    pol = ScriptedPolicy(lambda k, o: _hold(o, 0.0, grip=1.0), n=100)
    dep = Deployment(arm, rig, ScriptedPlanner(sim.furniture, [Query(Skill.INSERT, leg, 0)]), pol,
                     SimRig(sim).sim_calibration().stabilize_target, SafetyConfig(), DeployConfig(clear_view=False))
    rec = dep.run(0)
    assert rec.outcome == "safe_stop" and "old" in rec.stop_reason and arm.stopped
    z = arm.judge_obs()["parts"][leg, 2]
    for _ in range(20):  # the stopped arm holds: nothing is opened, the leg stays up in the fingers
        arm.wait()
    o = arm.judge_obs()
    assert arm._target.grip > 0
    assert o["finger_contact"][leg].all()
    assert o["parts"][leg, 2] == pytest.approx(z, abs=0.003)


def test_a_camera_missing_from_the_set_stops(sim):
    rig = FreezingRig(SimRig(sim), n=2, drop="rear")
    arm, dep = _deployment(sim, ScriptedPolicy(lambda k, o: _hold(o), n=50), [STAB], rig=rig)
    rec = dep.run(0)
    assert rec.outcome == "safe_stop" and "rear" in rec.stop_reason and arm.stopped


def test_a_policy_exception_stops_the_arm_and_is_recorded(sim, tmp_path):
    def boom(k, o):
        if k == 3:
            raise RuntimeError("decoder exploded")
        return _hold(o)

    log = DeployLog(tmp_path / "log", {})
    arm, dep = _deployment(sim, ScriptedPolicy(boom, n=50), [STAB], log=log)
    rec = dep.run(0)
    assert rec.outcome == "error" and "decoder exploded" in rec.stop_reason and arm.stopped
    stop = [e for e in read_log(tmp_path / "log")[1] if e["type"] == "stop"]
    assert stop and "decoder exploded" in stop[0]["traceback"]


def test_a_non_finite_estimate_or_action_stops(sim):
    arm, dep = _deployment(sim, ScriptedPolicy(lambda k, o: _hold(o), n=50,
                                               estimate={"part_pos": np.array([np.nan, 0, 0])}), [STAB])
    rec = dep.run(0)
    assert rec.outcome == "safe_stop" and "part_pos" in rec.stop_reason and arm.stopped and rec.steps == 0
    arm, dep = _deployment(sim, ScriptedPolicy(lambda k, o: np.full(10, np.nan), n=50), [STAB])
    rec = dep.run(0)
    assert rec.outcome == "safe_stop" and "not finite" in rec.stop_reason and arm.stopped


def test_ctrl_c_stops_the_arm(sim):
    def interrupt(k, o):
        if k == 2:
            raise KeyboardInterrupt
        return _hold(o)

    arm, dep = _deployment(sim, ScriptedPolicy(interrupt, n=50), [STAB])
    rec = dep.run(0)
    assert rec.outcome == "interrupted" and arm.stopped and rec.steps == 2


def test_decision_and_time_limits_end_the_run(sim):
    arm, dep = _deployment(sim, ScriptedPolicy(lambda k, o: _hold(o), n=1), [STAB] * 10,
                           safety=SafetyConfig(max_decisions=3))
    rec = dep.run(0)
    assert rec.outcome == "decision_limit" and len(rec.queries) == 3
    arm, dep = _deployment(sim, ScriptedPolicy(lambda k, o: _hold(o), n=100), [STAB], safety=SafetyConfig(max_time_s=1.0))
    rec = dep.run(0)
    assert rec.outcome == "time_limit" and rec.steps <= 11  # 10 Hz on simulated time


def test_dry_run_commands_nothing(sim):
    pol = ScriptedPolicy(lambda k, o: _hold(o, 0.02), n=5)
    arm, dep = _deployment(sim, pol, [STAB], config=DeployConfig(clear_view=False, dry_run=True))
    p0 = arm.state().tool_pos.copy()
    rec = dep.run(0)
    assert rec.outcome == "planner_done" and rec.steps == 5 and arm._target is not None
    assert np.allclose(arm._target.pos, p0)  # the arm held its start pose: the policy's targets never reached it
    assert np.linalg.norm(arm.state().tool_pos - p0) < 2e-3


class Tripwire(dict):
    """An observation whose privileged entries raise unless the judge reads them."""

    PRIVILEGED = ("parts", "contacts", "assembled", "engaged", "finger_contact")
    judging = False

    def __getitem__(self, k):
        if k in self.PRIVILEGED and not Tripwire.judging:
            raise AssertionError(f"the deployment loop read the simulator's {k!r}")
        return super().__getitem__(k)

    def get(self, k, default=None):
        return self[k] if k in self else default


class TripwireEnv:
    def __init__(self, env):
        self.env = env
        self.unwrapped = env.unwrapped

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        return Tripwire(obs), info

    def step(self, a):
        obs, *rest = self.env.step(a)
        return (Tripwire(obs), *rest)


@pytest.mark.slow
def test_the_shipped_models_and_the_planner_run_on_the_rig_path_without_the_truth(tmp_path):
    import torch

    from qdp.agent.deploy import low_level_for, planner_for
    from qdp.planner.rules import RuleBasedPlanner

    torch.set_num_threads(1)
    env = AssemblyEnv(furniture="one_leg", randomness="med", max_episode_steps=10**7)
    spec = env.furniture
    arm, rig = SimArm(TripwireEnv(env)), SimRig(env)
    arm.reset(20000)
    low = low_level_for(spec, "checkpoints/qdp_cpu_square_table")
    judge = sim_judge(arm, spec)

    def guarded(q):
        Tripwire.judging = True
        try:
            return judge(q)
        finally:
            Tripwire.judging = False

    log = DeployLog(tmp_path / "log", {})
    dep = Deployment(arm, rig, planner_for(spec, low, RuleBasedPlanner()), low,
                     rig.sim_calibration().stabilize_target, SafetyConfig(), DeployConfig(max_steps=8), log=log,
                     judge=guarded)
    rec = dep.run(20000)
    env.close()
    assert rec.outcome == "step_limit", rec.stop_reason
    assert rec.steps == 8 and rec.queries[0]["name"] == "stabilize tabletop"
    ev = read_log(tmp_path / "log")[1]
    steps = [e for e in ev if e["type"] == "step"]
    assert all(e["estimate"]["part_pos"] is not None for e in steps)  # QDP's estimates are logged
    dec = [e for e in ev if e["type"] == "decision"]
    assert dec[1]["query"] == "stabilize tabletop" and dec[1]["answer"]
    assert (tmp_path / "log" / "frames" / "plan_01.png").is_file()
    with np.load(tmp_path / "log" / "frames" / "000005.npz") as z:
        assert z["cloud"].shape == (low.encoder.cfg.n_points, 3)
    json.dumps(rec.as_dict())


class RecordingEnv:
    """An env wrapper keeping every action it is given."""

    def __init__(self, env):
        self.env, self.unwrapped, self.actions = env, env.unwrapped, []

    def reset(self, **kw):
        self.actions = []
        return self.env.reset(**kw)

    def step(self, a):
        self.actions.append(np.array(a, dtype=np.float64))
        return self.env.step(a)


@pytest.mark.slow
def test_a_simulated_deployment_makes_the_same_calls_as_the_rendered_hierarchy_evaluation():
    """``qdp deploy --arm sim --rig sim`` and ``qdp eval-hierarchy --cloud rendered`` run the same
    loop: on the same seed, models and planner, the same queries and the same commands (to the
    rounding of the 6-D rotation's round trip through a rotation matrix), as long as the safety
    filter has nothing to clip."""
    import torch

    from qdp.agent.deploy import low_level_for, planner_for
    from qdp.agent.hierarchy import AgentConfig, HierarchicalAgent
    from qdp.evaluation.deployable import observer_factory
    from qdp.planner.rules import RuleBasedPlanner

    torch.set_num_threads(1)
    steps = 20
    env = RecordingEnv(AssemblyEnv(furniture="one_leg", randomness="med", max_episode_steps=10**7))
    spec = env.unwrapped.furniture
    low = low_level_for(spec, "checkpoints/qdp_cpu_square_table")
    agent = HierarchicalAgent(planner_for(spec, low, RuleBasedPlanner()), low,
                              AgentConfig(max_steps=steps, max_failures=30), make_observer=observer_factory("rendered"))
    ep = agent.run_episode(env, 20000)
    a_eval = list(env.actions)

    arm, rig = SimArm(env), SimRig(env)
    arm.reset(20000)
    low = low_level_for(spec, "checkpoints/qdp_cpu_square_table")
    dep = Deployment(arm, rig, planner_for(spec, low, RuleBasedPlanner()), low, rig.sim_calibration().stabilize_target,
                     SafetyConfig(), DeployConfig(max_steps=steps))
    rec = dep.run(20000)
    a_dep = list(env.actions)
    env.env.close()
    assert [q.name for q in ep.queries] == [q["name"] for q in rec.queries]
    assert rec.safety["step"] == rec.safety["rotation"] == rec.safety["workspace"] == 0
    n = min(len(a_eval), len(a_dep))
    assert n >= steps

    def applied(a):  # what the env applies: position, the rotation the 6-D vector stands for, grip
        return np.concatenate([a[:3], mat_from_rot6d(a[3:9]).ravel(), a[9:]])

    np.testing.assert_allclose(np.stack([applied(a) for a in a_dep[:n]]),
                               np.stack([applied(a) for a in a_eval[:n]]), atol=1e-6)
