"""Figures on matplotlib: the learning curves (Fig. 3) and the Sankey diagram (Fig. 7).

Inputs are fabricated ``qdp-curves`` / ``qdp-eval`` dicts; images go to pytest's tmp_path.
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from qdp.evaluation import plots
from qdp.evaluation.reports import ResultsError

SKILLS = ["stabilize", "grasp", "insert", "screw"]


def _curves() -> dict:
    series = {}
    for name, fin in (("QDP", (0.95, 0.64, 0.59, 0.8)), ("QDP-A", (0.9, 0.6, 0.5, 0.7)),
                      ("DP3", (0.83, 0.47, 0.09, 0.17)), ("BC", (0.92, 0.41, 0.0, 0.08))):
        pts = []
        for k, step in enumerate([500, 1000, 1500, 2000, 2500, 3000]):
            g = 1 - np.exp(-(k + 1) / 2)
            ps = {s: {"mean": float(f * g), "std": float(0.03 + 0.05 * (1 - g))} for s, f in zip(SKILLS, fin)}
            pts.append({"training_step": step, "per_skill": ps,
                        "task_success": {"mean": float(np.prod(fin) * g ** 4), "std": 0.04}})
        series[name] = pts
    return {"schema": "qdp-curves", "schema_version": 1, "furniture": "one_leg", "series": series}


def _result(rates, n=100, seed=3, pose_share=0.4) -> dict:
    """A minimal qdp-eval dict whose episodes follow chained per-skill ``rates``."""
    rng = random.Random(seed)
    eps = []
    for k in range(n):
        outs, ok = [], True
        for s in SKILLS:
            if rates[s] is None:
                continue
            good = rng.random() < rates[s]
            cause = None if good else ("pose_estimation" if rng.random() < pose_share else "manipulation")
            outs.append({"skill": s, "success": good, "steps": 50, "cause": cause})
            if not good:
                ok = False
                break
        eps.append({"seed": k, "repetition": 0, "success": ok, "steps": 50 * len(outs), "outcomes": outs})
    per_skill = {s: {"mean": rates[s], "std": 0.0, "per_repetition": [rates[s]]} if rates[s] is not None
                 else {"mean": None, "std": None, "per_repetition": [None]} for s in SKILLS}
    return {"schema": "qdp-eval", "schema_version": 1, "name": "qdp", "label": "QDP", "policy": "qdp",
            "furniture": "one_leg", "randomness": "med", "skills": SKILLS, "rollouts": n, "repetitions": 1,
            "per_skill": per_skill, "task_success": {"mean": float(np.mean([e["success"] for e in eps])),
                                                     "std": 0.0, "per_repetition": [0.0]},
            "episodes": eps}


def _colors_present(img: Image.Image, color, tol: int = 12) -> int:
    a = np.asarray(img.convert("RGB")).astype(int)
    return int((np.abs(a - np.array(color)).max(axis=2) <= tol).sum())


def test_learning_curves_draw_every_series_in_its_colour(tmp_path: Path):
    p = plots.learning_curves_png(_curves(), tmp_path / "curves.png")
    img = Image.open(p)
    # 5 panels (4 skills + task) in rows of 3 and a legend cell: 3 x 2 grid of 400 x 300 px panels
    assert img.size == (3 * (78 + 400 + 24) + 20, 78 + 2 * (42 + 300 + 58) + 16)
    assert (np.asarray(img.convert("RGB")).min(axis=2) < 200).mean() > 0.03   # not blank
    for name in _curves()["series"]:
        assert _colors_present(img, plots.SERIES_COLORS[name]) > 200, name


def test_learning_curves_leave_a_gap_for_an_unreached_skill(tmp_path: Path):
    curves = _curves()
    curves["series"] = {"BC": curves["series"]["BC"]}
    for pt in curves["series"]["BC"][:3]:
        pt["per_skill"]["screw"] = {"mean": None, "std": None}
    p = plots.learning_curves_png(curves, tmp_path / "c.png")
    assert _colors_present(Image.open(p), plots.SERIES_COLORS["BC"]) > 100
    with pytest.raises(ResultsError, match="non-empty list"):
        plots.learning_curves_png(dict(curves, series={"BC": []}), tmp_path / "bad.png")
    assert not (tmp_path / "bad.png").exists()


def test_sankey_png_shows_every_cause_and_the_assembled_node(tmp_path: Path):
    r = _result({"stabilize": 0.95, "grasp": 0.7, "insert": 0.6, "screw": 0.8})
    r["episodes"][5]["outcomes"][-1] = {"skill": r["episodes"][5]["outcomes"][-1]["skill"], "success": False,
                                       "steps": 10, "cause": "sim_unstable"}
    r["episodes"][5]["success"] = False
    img = Image.open(plots.sankey_png(r, tmp_path / "sankey.png"))
    assert img.size[0] == plots.W_SANKEY and 640 <= img.size[1] <= 1000
    assert (np.asarray(img.convert("RGB")).min(axis=2) < 200).mean() > 0.05
    for c in ("pose_estimation", "manipulation", "sim_unstable"):
        assert _colors_present(img, plots.CAUSE_COLORS[c], tol=6) > 20, c
    assert _colors_present(img, plots.DONE_COLOR, tol=6) > 100
    h = plots.sankey_html(r, tmp_path / "sankey.html")
    assert "sankey.png" in h.read_text() and "pose estimation" in h.read_text()
    with pytest.raises(ResultsError, match="no per-episode outcomes"):
        plots.sankey_png(dict(r, episodes=[]), tmp_path / "x.png")


def test_sankey_marks_a_skipped_stage_in_grey(tmp_path: Path):
    r = _result({"stabilize": None, "grasp": 0.7, "insert": 0.6, "screw": 0.8}, n=20)
    fl = plots.sankey_flows(r)
    assert fl["skipped"]["stabilize"] == 20 and fl["entered"]["stabilize"] == 0
    img = Image.open(plots.sankey_png(r, tmp_path / "s.png"))
    assert _colors_present(img, plots.SKIP_COLOR, tol=3) > 300


def test_sankey_flows_count_every_episode_once():
    r = _result({"stabilize": 0.95, "grasp": 0.7, "insert": 0.6, "screw": 0.8})
    fl = plots.sankey_flows(r, max_episodes=100)
    fails = sum(n for f in fl["failed"].values() for n in f.values())
    assert fl["entered"]["start"] == 100 and fl["assembled"] + fails == 100
    assert fl["assembled"] == sum(e["success"] for e in r["episodes"])
