"""The scripted expert: state machines, orders, the policy contract, recovery."""

import numpy as np
import pytest

from qdp.assembly import NO_CONTACT, Query, Skill, square_table
from qdp.assembly.transforms import wrap_angle
from qdp.assembly.predicates import skill_succeeded
from qdp.expert.policy import ExpertPolicy, random_assembly_order, task_queries
from qdp.policies.base import Policy
from qdp.rollout.runner import run_task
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


@pytest.mark.slow
def test_expert_assembles_one_leg_from_a_fresh_layout(env):
    obs, _ = env.reset(seed=3)
    spec = env.furniture
    order = random_assembly_order(spec, np.random.default_rng(3))
    policy = ExpertPolicy(spec, seed=3)
    res, obs = run_task(env, policy, task_queries(spec, order), seed=3, order=order, obs=obs)
    assert [o.skill for o in res.outcomes] == ["stabilize", "grasp", "insert", "screw"]
    assert all(o.success for o in res.outcomes), res
    assert res.success


@pytest.mark.slow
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


def _standing(x: float, y: float, yaw: float = 0.0) -> np.ndarray:
    """A pose row (position, quaternion wxyz) of a leg standing on the table."""
    from qdp.assembly.transforms import mat_to_quat, rot_z

    up = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # leg y axis up
    return np.concatenate([[x, y, 0.05625], mat_to_quat(rot_z(yaw) @ up)])


def _crowded_layout() -> np.ndarray:
    """leg1 with neighbours 50 mm away on three sides: leg2 (+x), leg3 (+y), leg4 (-x)."""
    top = np.concatenate([[0.62, 0.1, 0.0156], _standing(0, 0)[3:]])
    return np.stack([top, _standing(0.50, -0.15), _standing(0.55, -0.15), _standing(0.50, -0.10),
                     _standing(0.45, -0.15)])


def test_grasp_room_sees_the_fingers_sweep_and_orders_wait_for_a_crowded_leg():
    from qdp.expert.grasp_geometry import CLEARANCE_WANTED, grasp_room
    from qdp.expert.policy import order_executable

    spec, parts = square_table(), _crowded_layout()
    # Closing along x hits leg2 / leg4, along y (or up to 30 degrees off) sweeps into leg3.
    assert grasp_room(spec, parts, 1, skip={0}) < 0
    # With leg3 gone, the fingers close along y between leg2 and leg4 with room to spare.
    assert grasp_room(spec, parts, 1, skip={0, 3}) > CLEARANCE_WANTED
    assert not order_executable(spec, parts, [(1, 0), (2, 1), (3, 2), (4, 3)])
    assert order_executable(spec, parts, [(3, 0), (1, 1), (2, 2), (4, 3)])
    for s in range(5):
        order = random_assembly_order(spec, np.random.default_rng(s), parts=parts)
        assert order_executable(spec, parts, order)
        assert [i for i, _ in order].index(3) < [i for i, _ in order].index(1)


def test_order_check_never_changes_a_one_leg_draw():
    from qdp.assembly import one_leg

    spec, parts = one_leg(), _crowded_layout()
    for s in range(5):  # leg4 alone: whether or not it is crowded, the first draw stands
        assert random_assembly_order(spec, np.random.default_rng(s), parts=parts) == \
            random_assembly_order(spec, np.random.default_rng(s))


def test_grasp_of_a_crowded_leg_leaves_its_neighbour_standing():
    """Seed 66 (medium): leg3 stands 49 mm from leg4, diagonally. Closing face-aligned on leg4
    swept a finger into leg3 and knocked it over; the expert now closes 20-30 degrees off."""
    env = AssemblyEnv(furniture="square_table", randomness="med")
    try:
        obs, _ = env.reset(seed=66)
        spec = env.furniture
        leg, nb = spec.part_id("leg4"), spec.part_id("leg3")
        assert np.linalg.norm(obs["parts"][leg, :2] - obs["parts"][nb, :2]) < 0.055
        policy = ExpertPolicy(spec, seed=66)
        q = Query(Skill.GRASP, leg, NO_CONTACT)
        res, obs = run_task(env, policy, [q], seed=66, order=[(leg, 0)], obs=obs)
        assert res.outcomes[0].success
        assert obs["parts"][nb, 2] > 0.05, "the neighbouring leg was knocked over"
    finally:
        env.close()


def test_screw_runs_until_the_leg_is_seated_not_just_inside_the_tolerance():
    from qdp.assembly import predicates as P
    from qdp.assembly.transforms import rot_y
    from qdp.expert.config import ScrewTuning

    spec = square_table()
    top = np.eye(4)
    leg, hole = spec.part_id("leg2"), spec.contact_id("hole1")
    seated = spec.assembled_rel_pose("leg2", "hole1")
    state = P.SceneState(
        part_poses=np.stack([top] + [np.eye(4)] * 4), ee_pose=np.eye(4), gripper_width=0.0,
        finger_contact=np.zeros((5, 2), bool), engaged=np.full(4, -1), table_height=0.0,
        stabilize_target=top)
    for turn_deg, tight in ((0.0, True), (6.0, True), (15.0, False)):
        state.part_poses[leg] = seated.copy()
        state.part_poses[leg][:3, :3] = seated[:3, :3] @ rot_y(np.deg2rad(turn_deg))
        assert P.is_assembled(spec, state, leg, hole)  # 15 degrees is inside FurnitureBench's 20
        assert (P.seated_alignment(spec, state, leg, hole) >= ScrewTuning().seated_cos) == tight


def test_screw_splits_a_wrist_turn_past_half_a_turn_so_it_goes_the_chosen_way():
    """A grasp yaw 180 degrees away (wrist joint 7 near its limit after the insertion) must be
    reached by turning the way the joint-limit check chose, not the short way round into the
    limit (seed 1 of square_table low before the fix: the hand stopped short, the screw turn
    then went the unscrewing way and the leg came out past the thread's start)."""
    from qdp.assembly.transforms import mat_to_quat, quat_to_mat, rot_z, yaw_of
    from qdp.expert.config import ExpertConfig
    from qdp.expert.machine import R_DOWN
    from qdp.expert.screw import Screw

    spec, cfg = square_table(), ExpertConfig()
    m = Screw(spec, spec.part_id("leg2"), spec.contact_id("hole1"), cfg, np.random.default_rng(0))
    yaw_now = np.deg2rad(-156.8)
    obs = {"robot": {"ee_quat": mat_to_quat(rot_z(yaw_now) @ R_DOWN)}}
    target = yaw_now + np.deg2rad(180.5)  # the turn the joint-limit check asks for: +180.5 degrees
    m._enter(Screw.Phase.APPROACH, np.zeros(3), m._yaw_goal(obs, target), -1.0, timeout=30)
    m.cmd_pos, m.cmd_R = np.zeros(3), rot_z(yaw_now) @ R_DOWN
    yaws = [yaw_now]
    for _ in range(20):
        m._advance_yaw()
        m._command(obs)
        yaws.append(yaws[-1] + float(wrap_angle(yaw_of(m.cmd_R @ R_DOWN.T) - yaws[-1])))
    assert np.all(np.diff(yaws) >= -1e-9), np.rad2deg(yaws)  # never the other way round
    assert abs(yaws[-1] - target) < 1e-6
    # a turn within max_direct_turn is commanded directly, as before
    R = m._yaw_goal(obs, yaw_now + np.deg2rad(95.0))
    assert m._yaw_final is None and abs(wrap_angle(yaw_of(R @ R_DOWN.T) - yaw_now - np.deg2rad(95.0))) < 1e-9
    assert np.allclose(quat_to_mat(obs["robot"]["ee_quat"]), rot_z(yaw_now) @ R_DOWN)


@pytest.mark.slow
def test_expert_screws_a_second_square_table_leg_with_the_wrist_near_its_limit():
    """square_table low, seed 1: the second leg's insertion leaves wrist joint 7 at 2.86 rad
    (limit 2.90), so its screw must first turn the wrist ~180 degrees back. Under the honest
    thread (qdp-mujoco-2) the screw failed there (the leg turned out and disengaged); it must
    seat both legs, the first staying assembled, without a leg ever coming out of its thread."""
    from qdp.assembly.predicates import is_assembled, scene_state_from_obs

    env = AssemblyEnv(furniture="square_table", randomness="low")
    try:
        seed = 1
        obs, _ = env.reset(seed=seed)
        spec = env.furniture
        order = random_assembly_order(spec, np.random.default_rng(seed), parts=obs["parts"])
        policy = ExpertPolicy(spec, seed=seed)
        queries = task_queries(spec, order[:2])
        released = []
        res, obs = run_task(env, policy, queries, seed=seed, order=order[:2], obs=obs,
                            on_step=lambda o, a, q, first: released.extend(env.unwrapped.sim.released))
        assert [o.success for o in res.outcomes] == [True] * 7, res
        assert released == []
        st = scene_state_from_obs(obs)
        for leg, hole in order[:2]:
            assert is_assembled(spec, st, leg, hole)
    finally:
        env.close()


def test_the_stabilize_drag_goes_round_a_leg_in_its_way():
    """The tabletop is dragged straight to the corner when nothing stands in the way, and by an
    L-shaped route when a standing leg would be swept over (the high layout that knocked a leg
    over in every episode); legs over the tabletop move with it and are no obstacle."""
    from qdp.assembly.furniture import get_furniture
    from qdp.expert.stabilize import drag_route

    spec = get_furniture("square_table")
    parts = np.zeros((5, 7))
    parts[:, 3] = 1.0  # identity rotations
    parts[0, :2] = [0.40, -0.12]            # the tabletop
    goal = np.array([0.55, 0.06])
    far = [[0.40, 0.25], [0.25, -0.20], [0.30, 0.20], [0.25, 0.05]]
    parts[1:, :2] = far
    assert [list(w) for w in drag_route(spec, parts, 0, goal, 0.01)] == [list(goal)]
    parts[2, :2] = [0.475, -0.03]           # a leg on the straight line
    route = drag_route(spec, parts, 0, goal, 0.01)
    assert len(route) == 2 and np.allclose(route[-1], goal)
    parts[2, :2] = [0.41, -0.11]            # a leg standing in the tabletop: carried, not in the way
    assert len(drag_route(spec, parts, 0, goal, 0.01)) == 1
