"""The cell's layout and the shape variants live in assembly, below both the simulator and perception."""

import numpy as np

from qdp.assembly import shapes
from qdp.assembly.furniture import get_furniture


def test_twisted_leg_turns_its_top_and_keeps_its_bottom(tmp_path, monkeypatch):
    monkeypatch.setenv("QDP_CACHE", str(tmp_path))
    from qdp.perception.meshes import load_obj

    spec = get_furniture("square_table")
    y0, y1 = shapes.leg_body_span(spec)
    V0, F0 = load_obj(shapes.part_mesh(spec, "leg4"))
    V1, F1 = load_obj(shapes.part_mesh(spec, "leg4", "twisted"))
    assert shapes.part_mesh(spec, "leg4", "twisted").parent == tmp_path / "meshes"
    T0, T1 = V0[F0], V1[F1]
    assert T0.shape == T1.shape
    np.testing.assert_allclose(T1[..., 1], T0[..., 1], atol=1e-7)       # heights unchanged
    low = T0[..., 1] <= y0
    np.testing.assert_allclose(T1[low], T0[low], atol=1e-6)              # below the span: untouched
    top = T0[..., 1] >= y1 - 1e-9
    r0 = np.hypot(T0[top][:, 0], T0[top][:, 2])
    a = np.arctan2(T1[top][:, 0], T1[top][:, 2]) - np.arctan2(T0[top][:, 0], T0[top][:, 2])
    a = (a + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(a[r0 > 1e-3], shapes.TWIST_ANGLE, atol=1e-4)  # the top turned by 30 deg
