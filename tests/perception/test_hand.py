"""The hand reaches perception as data: the file perception reads matches the simulator's export."""

import hashlib
import numpy as np
import pytest

from qdp.perception.hand import COMPONENTS, gripper_geometry, hand_meshes

# sha1 of the hand, left, right float32 samples (2048 points, seed 7) that the shipped models'
# clouds were drawn from when the gripper was read from MuJoCo inside perception
SHIPPED_GRIPPER = "1bc509f341098c384d2bfde33e8a42adc4e8ba9f"


def test_hand_file_read_by_perception_equals_the_simulators_export(tmp_path, monkeypatch):
    from qdp.sim.hand_geometry import hand_meshes as export
    from qdp.sim.hand_geometry import write_hand_file

    monkeypatch.setenv("QDP_CACHE", str(tmp_path))
    write_hand_file("panda")
    fresh = export("panda")
    geo = hand_meshes.__wrapped__("panda")
    for c in COMPONENTS:
        V, F = geo.meshes[c]
        np.testing.assert_array_equal(V, fresh[f"{c}_vertices"])
        np.testing.assert_array_equal(F, fresh[f"{c}_faces"])
    np.testing.assert_array_equal(geo.left_axis, fresh["left_axis"])
    np.testing.assert_array_equal(geo.right_axis, fresh["right_axis"])


def test_gripper_samples_are_the_shipped_ones(tmp_path, monkeypatch):
    from qdp.sim.hand_geometry import write_hand_file

    monkeypatch.setenv("QDP_CACHE", str(tmp_path))
    write_hand_file("panda")
    g = gripper_geometry.__wrapped__("panda", n=2048, seed=7)
    assert hashlib.sha1(b"".join(getattr(g, k).tobytes() for k in COMPONENTS)).hexdigest() == SHIPPED_GRIPPER
    assert g.areas.tolist() == [0.060064178918185746, 0.011386993433148996, 0.011386993433148997]
    np.testing.assert_allclose([np.linalg.norm(g.left_axis), np.linalg.norm(g.right_axis)], 1.0)
    assert g.left_axis @ g.right_axis == pytest.approx(-1.0)  # the fingers open away from each other


def test_missing_hand_file_names_the_fix(tmp_path, monkeypatch):
    monkeypatch.setenv("QDP_CACHE", str(tmp_path))
    with pytest.raises(ValueError, match="python -m qdp.sim.hand_geometry --robot kinova"):
        hand_meshes.__wrapped__("kinova")


def test_qdp_command_exports_a_missing_hand_file(tmp_path, monkeypatch):
    from qdp.cli.main import _ensure_derived_assets
    from qdp.common.cache import hand_file

    monkeypatch.setenv("QDP_CACHE", str(tmp_path))
    assert not hand_file("panda").exists()
    _ensure_derived_assets()
    assert hand_file("panda").is_file()
    assert hand_meshes.__wrapped__("panda").digest == hand_meshes("panda").digest


def test_perception_imports_neither_the_simulator_nor_mujoco():
    import ast
    from pathlib import Path

    import qdp.perception

    found = set()
    for f in Path(qdp.perception.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):  # function-level imports included
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            for n in names:
                if n == "mujoco" or n.startswith("mujoco.") or n == "qdp.sim" or n.startswith("qdp.sim."):
                    found.add((f.name, n))
    assert not found, f"perception imports the simulator: {sorted(found)}"
