"""The scripted expert: state machines, orders, the policy contract, recovery."""

import numpy as np
import pytest

from qdp.assembly import NO_CONTACT, Query, Skill, square_table
from qdp.evaluation.rollout import run_task
from qdp.expert.policy import ExpertPolicy, random_assembly_order, skill_succeeded, task_queries
from qdp.policies.base import Policy
from qdp.sim.env import AssemblyEnv


@pytest.fixture(scope="module")
def env():
    e = AssemblyEnv(furniture="one_leg", randomness="low")
    yield e
    e.close()


def test_expert_meets_the_policy_contract():
    assert isinstance(ExpertPolicy(square_table()), Policy)


def test_random_orders_are_executable_permutations():
    spec = square_table()
    orders = {tuple(random_assembly_order(spec, np.random.default_rng(s))) for s in range(20)}
    assert len(orders) > 10
    for o in orders:
        assert sorted(i for i, _ in o) == [1, 2, 3, 4] and sorted(j for _, j in o) == [0, 1, 2, 3]
    o = random_assembly_order(spec, np.random.default_rng(0), assembled={1: 2, 3: 0})
    assert sorted(i for i, _ in o) == [2, 4] and {j for _, j in o} == {1, 3}
    q = task_queries(spec, o)
    assert [x.skill for x in q] == [Skill.STABILIZE] + [Skill.GRASP, Skill.INSERT, Skill.SCREW] * 2


def test_grasp_machine_walks_its_states_and_ends_with_the_leg_grasped(env):
    obs, _ = env.reset(seed=0, options={"tabletop_in_corner": True})
    policy = ExpertPolicy(env.furniture, seed=0)
    q = Query(Skill.GRASP, env.furniture.part_id("leg4"), NO_CONTACT)
    for _ in range(120):
        if policy.done(obs, q):
            break
        obs, *_ = env.step(policy.act(obs, q))
    hist = policy.machine.history
    assert hist[:5] == ["RISE", "ABOVE", "DESCEND", "CLOSE", "LIFT"] and hist[-1] == "DONE"
    assert skill_succeeded(env.furniture, obs, q)


def test_expert_assembles_one_leg_from_a_fresh_layout(env):
    obs, _ = env.reset(seed=3)
    spec = env.furniture
    order = random_assembly_order(spec, np.random.default_rng(3))
    policy = ExpertPolicy(spec, seed=3)
    res, obs = run_task(env, policy, task_queries(spec, order), seed=3, order=order, obs=obs)
    assert [o.skill for o in res.outcomes] == ["stabilize", "grasp", "insert", "screw"]
    assert all(o.success for o in res.outcomes), res
    assert res.success


def test_expert_recovers_when_the_tabletop_is_pushed_during_insertion(env):
    obs, _ = env.reset(seed=1, options={"tabletop_in_corner": True})
    spec = env.furniture
    leg, hole = spec.part_id("leg4"), spec.contact_id("hole2")
    policy = ExpertPolicy(spec, seed=1)
    g = Query(Skill.GRASP, leg, NO_CONTACT)
    res, obs = run_task(env, policy, [g], seed=1, order=[(leg, hole)], obs=obs)
    assert res.outcomes[0].success
    ins = Query(Skill.INSERT, leg, hole)
    for k in range(150):
        if policy.done(obs, ins):
            break
        if k == 8:  # the tabletop is knocked out of the corner while the leg is carried over
            env.push_part("tabletop", linear_velocity=(-0.25, -0.15, 0.0))
        obs, *_ = env.step(policy.act(obs, ins))
    assert skill_succeeded(spec, obs, ins)
    res, obs = run_task(env, policy, [Query(Skill.SCREW, leg, hole)], seed=1, order=[(leg, hole)], obs=obs)
    assert res.outcomes[0].success
