"""The queried states: the rotation-invariant form of a part's rotation."""

import numpy as np

from qdp.policies.qdp.states import leg_swing, part_rotation


def test_rotation_invariant_form_ignores_turns_about_the_part_axis():
    from qdp.assembly.furniture import get_furniture
    from qdp.assembly.transforms import axis_angle_to_quat, mat_to_quat, quat_to_mat

    spec = get_furniture("square_table")
    leg, top = spec.part_id("leg1"), spec.part_id(spec.base)
    tilt = axis_angle_to_quat(np.array([1.0, 0, 0]), 0.2)
    R0 = quat_to_mat(tilt)
    twist = quat_to_mat(axis_angle_to_quat(np.array([0, 1.0, 0]), 0.7))  # about the part's own y axis
    a = part_rotation(spec, np.array(leg), mat_to_quat(R0))
    b = part_rotation(spec, np.array(leg), mat_to_quat(R0 @ twist))
    assert np.allclose(a, b, atol=1e-9)
    # a standing leg (y up) has zero swing; tilting it by 0.2 rad about x gives |swing| = 0.2
    up = mat_to_quat(np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]))
    assert np.allclose(part_rotation(spec, np.array(leg), up), 0.0, atol=1e-9)
    assert np.isclose(np.linalg.norm(leg_swing(quat_to_mat(axis_angle_to_quat(np.array([1.0, 0, 0]), 0.2)
                                                           ) @ quat_to_mat(up))), 0.2)
    # the tabletop: a quarter turn in the table plane looks the same, an eighth does not
    yaw = lambda t: mat_to_quat(quat_to_mat(axis_angle_to_quat(np.array([0, 0, 1.0]), t)) @ quat_to_mat(up))
    f = lambda t: part_rotation(spec, np.array(top), yaw(t))
    assert np.allclose(f(0.3), f(0.3 + np.pi / 2), atol=1e-9)
    assert not np.allclose(f(0.3), f(0.3 + np.pi / 4), atol=1e-3)
