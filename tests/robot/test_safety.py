"""The safety filter's rules on single commands (the loop's stops: tests/agent/test_deploy.py)."""

from __future__ import annotations

import numpy as np
import pytest

from qdp.assembly.transforms import mat_to_quat, rot_z
from qdp.robot.base import ArmState, ToolCommand
from qdp.robot.safety import SafetyConfig, SafetyFilter, SafetyStop, check_estimate


def _state(pos=(0.5, 0.0, 0.3), R=None):
    R = np.diag([1.0, -1.0, -1.0]) if R is None else R
    return ArmState(0.0, np.zeros(7), np.zeros(7), np.array(pos, float), mat_to_quat(R), np.zeros(6), 0.08)


def test_inside_limits_the_command_passes_unchanged():
    f = SafetyFilter(SafetyConfig(), 0.1)
    st = _state()
    cmd = ToolCommand(np.array([0.51, 0.01, 0.29]), np.diag([1.0, -1.0, -1.0]), 1.0)
    out = f.filter(cmd, st)
    assert np.array_equal(out.pos, cmd.pos) and np.array_equal(out.rot, cmd.rot) and out.grip == 1.0
    assert out.notes == () and f.counters.commands == 1


def test_workspace_box_clips_and_reports():
    f = SafetyFilter(SafetyConfig(workspace_min=(0.3, -0.2, 0.05), workspace_max=(0.7, 0.2, 0.4), max_speed=10.0), 0.1)
    out = f.filter(ToolCommand(np.array([0.9, -0.5, 0.0]), np.eye(3), -1.0), _state((0.6, 0.0, 0.2)))
    assert np.allclose(out.pos, [0.7, -0.2, 0.05])
    assert "workspace" in out.notes and f.counters.workspace == 1


def test_step_limit_shortens_along_the_same_direction():
    cfg = SafetyConfig(max_speed=0.1)  # 10 mm per 0.1 s period
    f = SafetyFilter(cfg, 0.1)
    st = _state()
    out = f.filter(ToolCommand(st.tool_pos + np.array([0.3, 0.4, 0.0]), np.diag([1.0, -1.0, -1.0]), 1.0), st)
    d = out.pos - st.tool_pos
    assert np.linalg.norm(d) == pytest.approx(0.01)
    assert np.allclose(d / np.linalg.norm(d), [0.6, 0.8, 0.0])
    assert "step" in out.notes and f.counters.step == 1


def test_rotation_limit_turns_part_of_the_way_about_the_same_axis():
    f = SafetyFilter(SafetyConfig(max_rot_speed=1.0), 0.1)  # 0.1 rad per period
    R0 = np.diag([1.0, -1.0, -1.0])
    st = _state(R=R0)
    out = f.filter(ToolCommand(st.tool_pos, R0 @ rot_z(0.5), 1.0), st)
    dR = R0.T @ out.rot
    assert np.arctan2(dR[1, 0], dR[0, 0]) == pytest.approx(0.1, abs=1e-9)
    assert np.allclose(out.rot @ out.rot.T, np.eye(3), atol=1e-12)
    assert "rotation" in out.notes


def test_non_finite_command_and_estimate_stop():
    f = SafetyFilter(SafetyConfig(), 0.1)
    with pytest.raises(SafetyStop, match="non-finite"):
        f.filter(ToolCommand(np.array([np.nan, 0, 0.3]), np.eye(3), 1.0), _state())
    with pytest.raises(SafetyStop, match="part_pos"):
        check_estimate({"part_pos": np.array([0.1, np.inf, 0.0])})
    check_estimate({"part_pos": np.zeros(3), "query": "not an array"})
    check_estimate(None)


@pytest.mark.parametrize("bad", [dict(max_speed=0), dict(max_frame_age_s=-1), dict(max_decisions=0),
                                 dict(workspace_min=(0.8, 0, 0), workspace_max=(0.2, 1, 1))])
def test_bad_limits_are_refused(bad):
    with pytest.raises(ValueError):
        SafetyConfig(**bad)
