"""The pure domain model: transforms, furniture specs, queries and the assembled check."""

import numpy as np
import pytest

from qdp.assembly import NO_CONTACT, Query, Skill, get_furniture, one_leg, square_table
from qdp.assembly.predicates import (
    SceneState, assembled_pairs, grasped, stabilized, task_success, within_assembly_tolerance,
)
from qdp.assembly.transforms import (
    make_pose, mat_from_rot6d, mat_to_quat, quat_mul, quat_to_mat, rot6d_from_mat, rot_x, rot_y,
    rot_z,
)


def test_quaternion_and_6d_round_trips(rng):
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = quat_to_mat(q)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
        q2 = mat_to_quat(R)
        assert np.allclose(quat_to_mat(q2), R, atol=1e-10)
        assert np.allclose(mat_from_rot6d(rot6d_from_mat(R)), R, atol=1e-10)
    a, b = rng.normal(size=4), rng.normal(size=4)
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    assert np.allclose(quat_to_mat(quat_mul(a, b)), quat_to_mat(a) @ quat_to_mat(b), atol=1e-10)


def test_rot6d_rejects_degenerate_input():
    with pytest.raises(ValueError, match="parallel"):
        mat_from_rot6d(np.array([1.0, 0, 0, 2.0, 0, 0]))
    with pytest.raises(ValueError, match="zero norm"):
        mat_from_rot6d(np.zeros(6))


def test_square_table_matches_furnituresim():
    spec = square_table()
    assert [p.name for p in spec.parts] == ["tabletop", "leg1", "leg2", "leg3", "leg4"]
    assert spec.part("tabletop").mass == pytest.approx(0.151)
    assert spec.part("leg1").mass == pytest.approx(0.0231)
    holes = np.array([c.pose[:3, 3] for c in spec.contacts])
    assert np.allclose(np.abs(holes[:, [0, 2]]), 0.05625)
    assert np.allclose(holes[:, 1], 0.046875)
    assert spec.thread.pitch * spec.thread.turns_to_seat == pytest.approx(0.019)
    assert one_leg().targets == ("leg4",)
    assert set(spec.targets) == {"leg1", "leg2", "leg3", "leg4"}


def test_unknown_names_raise_with_choices():
    with pytest.raises(ValueError, match="square_table"):
        get_furniture("round_table")
    with pytest.raises(KeyError, match="leg1"):
        square_table().part_id("leg9")
    with pytest.raises(ValueError, match="stabilize"):
        Skill.parse("glue")


def test_query_one_hot_and_array():
    q = Query(Skill.INSERT, part=4, contact=2)
    oh = q.one_hot(4, 5, 4)
    assert oh.shape == (4, 5, 5) and oh.sum() == 1 and oh[2, 4, 2] == 1
    g = Query(Skill.parse("grasp"), part=1)
    assert g.contact == NO_CONTACT and g.one_hot(4, 5, 4)[1, 1, 4] == 1
    assert q.as_array().tolist() == [2, 4, 2]


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_assembled_check_position_tolerance(axis):
    spec = square_table()
    target = spec.contacts[0].pose
    for delta, ok in [(0.0049, True), (-0.0049, True), (0.0051, False), (-0.0051, False)]:
        rel = target.copy()
        rel[axis, 3] += delta
        assert within_assembly_tolerance(spec, rel, target, symmetry=4) is ok, (axis, delta)


@pytest.mark.parametrize("rot", [rot_x, rot_y, rot_z])
def test_assembled_check_rotation_tolerance(rot):
    spec = square_table()
    target = spec.contacts[0].pose
    # cos >= 0.94 is about 19.95 degrees
    for deg, ok in [(19.0, True), (-19.0, True), (21.0, False), (-21.0, False)]:
        rel = target.copy()
        rel[:3, :3] = rot(np.deg2rad(deg))
        assert within_assembly_tolerance(spec, rel, target, symmetry=1) is ok, (rot.__name__, deg)


def test_assembled_check_accepts_the_legs_square_symmetry_only():
    spec = square_table()
    target = spec.contacts[0].pose
    for deg, ok in [(90, True), (180, True), (270, True), (45, False), (108, True), (112, False)]:
        rel = target.copy()
        rel[:3, :3] = rot_y(np.deg2rad(deg))
        assert within_assembly_tolerance(spec, rel, target, symmetry=4) is ok, deg
    rel = target.copy()
    rel[:3, :3] = rot_y(np.pi / 2)
    assert not within_assembly_tolerance(spec, rel, target, symmetry=1)


def _state(spec, part_poses, **kw):
    base = dict(
        ee_pose=np.eye(4), gripper_width=0.08, finger_contact=np.zeros((spec.n_parts, 2), bool),
        engaged=-np.ones(spec.n_contacts, int), stabilize_target=make_pose([0.57, 0.08, 0.0156], rot_x(np.pi / 2)),
    )
    base.update(kw)
    return SceneState(part_poses=part_poses, **base)


def test_task_success_needs_distinct_holes():
    spec = square_table()
    top = make_pose([0.5, 0.0, 0.0156], rot_x(np.pi / 2))
    poses = np.array([top] + [top @ spec.contacts[k].pose for k in range(4)])
    st = _state(spec, poses)
    assert assembled_pairs(spec, st) == {1: 0, 2: 1, 3: 2, 4: 3}
    assert task_success(spec, st)
    poses[4] = poses[3]  # two legs in one hole
    assert not task_success(spec, _state(spec, poses))


def test_stabilized_and_grasped_predicates():
    spec = one_leg()
    tgt = make_pose([0.57, 0.08, 0.0156], rot_x(np.pi / 2))
    leg = make_pose([0.45, 0.0, 0.10], rot_x(np.pi / 2))
    poses = np.array([tgt.copy()] + [leg] * 4)
    st = _state(spec, poses, stabilize_target=tgt)
    assert stabilized(spec, st)
    poses[0][:3, :3] = rot_z(np.deg2rad(90 + 3)) @ rot_x(np.pi / 2)  # square: 93 deg == 3 deg
    assert stabilized(spec, _state(spec, poses, stabilize_target=tgt))
    poses[0][:3, :3] = rot_z(np.deg2rad(8)) @ rot_x(np.pi / 2)
    assert not stabilized(spec, _state(spec, poses, stabilize_target=tgt))
    poses[0] = tgt.copy()
    poses[0][0, 3] -= 0.02
    assert not stabilized(spec, _state(spec, poses, stabilize_target=tgt))

    ee = make_pose(leg[:3, 3] + [0, 0, 0.015])
    contact = np.zeros((5, 2), bool)
    contact[4] = True
    assert grasped(spec, _state(spec, poses, ee_pose=ee, finger_contact=contact), 4)
    contact[4, 1] = False
    assert not grasped(spec, _state(spec, poses, ee_pose=ee, finger_contact=contact), 4)
    contact[4] = True
    far = make_pose(leg[:3, 3] + [0, 0, 0.045])
    assert not grasped(spec, _state(spec, poses, ee_pose=far, finger_contact=contact), 4)
    low = poses.copy()
    low[4] = make_pose([0.45, 0.0, 0.05625], rot_x(np.pi / 2))  # standing on the table
    ee_low = make_pose(low[4][:3, 3] + [0, 0, 0.015])
    assert not grasped(spec, _state(spec, low, ee_pose=ee_low, finger_contact=contact), 4)
