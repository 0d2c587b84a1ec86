"""The evaluation's reports: Table 1 as Markdown, README splice, the Sankey counts and the report CLI
(the figures themselves are tested in tests/evaluation/test_plots.py).

Inputs are synthetic results files built here (fabricated but plausible numbers), written
under pytest's tmp_path; nothing touches results/.
"""

from __future__ import annotations

import argparse
import json
import random
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from qdp.evaluation import plots, reports
from qdp.evaluation.reports import (
    ResultsError,
    load_results,
    paper_table,
    splice_readme,
    write_table,
)

SKILLS = ["stabilize", "grasp", "insert", "screw"]


def fabricate_result(label: str, name: str, rates: dict[str, float | None], *, policy: str = "qdp",
                     breakdown: str | None = None, rollouts: int = 20, repetitions: int = 5, seed: int = 0,
                     pose_share: float = 0.5, furniture: str = "one_leg") -> dict:
    """A qdp-eval results dict whose per-skill figures are computed from simulated episodes.

    ``rates[skill]`` is the chance the skill succeeds given the previous one did (None: never
    attempted); a failure is pose estimation with chance ``pose_share``, else manipulation.
    """
    rng = random.Random(seed)
    episodes = []
    for rep in range(repetitions):
        for k in range(rollouts):
            outs, ok = [], True
            for s in SKILLS:
                p = rates[s]
                if p is None:
                    continue
                good = rng.random() < p
                cause = None if good else ("pose_estimation" if rng.random() < pose_share else "manipulation")
                outs.append({"skill": s, "success": good, "steps": rng.randint(30, 120), "cause": cause})
                if not good:
                    ok = False
                    break
            episodes.append({"seed": 10000 * rep + k, "repetition": rep, "success": ok,
                             "steps": sum(o["steps"] for o in outs), "outcomes": outs})
    per_skill, causes = {}, {}
    for s in SKILLS:
        per_rep, att_all, suc_all = [], 0, 0
        causes[s] = {"pose_estimation": 0, "manipulation": 0}
        for rep in range(repetitions):
            o = [x for e in episodes if e["repetition"] == rep for x in e["outcomes"] if x["skill"] == s]
            att, suc = len(o), sum(x["success"] for x in o)
            att_all, suc_all = att_all + att, suc_all + suc
            for x in o:
                if x["cause"]:
                    causes[s][x["cause"]] += 1
            if att:
                per_rep.append(suc / att)
        per_skill[s] = ({"mean": float(np.mean(per_rep)), "std": float(np.std(per_rep)), "per_repetition": per_rep,
                         "attempts": att_all, "successes": suc_all} if per_rep else
                        {"mean": None, "std": None, "per_repetition": [], "attempts": 0, "successes": 0})
    task = [np.mean([e["success"] for e in episodes if e["repetition"] == r]) for r in range(repetitions)]
    lengths = [e["steps"] for e in episodes]
    return {
        "schema": "qdp-eval", "schema_version": 1, "name": name, "label": label, "policy": policy,
        "furniture": furniture, "randomness": "med", "breakdown": breakdown, "rollouts": rollouts,
        "repetitions": repetitions, "training_step": 3000, "skills": SKILLS, "per_skill": per_skill,
        "task_success": {"mean": float(np.mean(task)), "std": float(np.std(task)), "per_repetition": [float(t) for t in task]},
        "failure_causes": causes,
        "episode_length": {"median": float(np.median(lengths)), "mean": float(np.mean(lengths))},
        "episodes": episodes,
    }


ROWS = [  # label, name, rates, kwargs (given shuffled, so the table must sort them)
    ("QDP v/ tabletop", "qdp_tabletop", {"stabilize": 0.9, "grasp": 0.85, "insert": 0.6, "screw": None}, {"breakdown": "tabletop"}),
    ("BC", "bc", {"stabilize": 0.9, "grasp": 0.4, "insert": 0.1, "screw": 0.2}, {"policy": "bc"}),
    ("Expert", "expert", {"stabilize": 1.0, "grasp": 1.0, "insert": 1.0, "screw": 1.0}, {"policy": "expert"}),
    ("QDP", "qdp", {"stabilize": 0.97, "grasp": 0.85, "insert": 0.8, "screw": 0.9}, {}),
    ("DP3", "dp3", {"stabilize": 0.85, "grasp": 0.5, "insert": 0.15, "screw": 0.3}, {"policy": "dp3"}),
    ("QDP w/o query", "qdp_wo_query", {"stabilize": 0.97, "grasp": 0.8, "insert": 0.2, "screw": 0.5}, {}),
    ("QDP v/ order", "qdp_order", {"stabilize": None, "grasp": 0.7, "insert": 0.5, "screw": 0.8}, {"breakdown": "order"}),
]


@pytest.fixture()
def results_dir(tmp_path: Path) -> Path:
    d = tmp_path / "eval"
    d.mkdir()
    for i, (label, name, rates, kw) in enumerate(ROWS):
        (d / f"{name}.json").write_text(json.dumps(fabricate_result(label, name, rates, seed=i, **kw)))
    return d


def _lines(table: str) -> list[str]:
    return [ln for ln in table.splitlines() if ln.startswith("| ")]


# ------------------------------------------------------------------------ loading and errors
def test_load_results_reads_without_modifying(results_dir: Path):
    paths = sorted(results_dir.glob("*.json"))
    before = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in paths}
    rows = load_results(paths)
    assert [r["_source"] for r in rows] == [str(p) for p in paths]
    assert {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in paths} == before


@pytest.mark.parametrize("mutate, expect", [
    (lambda d: d.update(schema="qdp-curves"), "learning-curves file"),
    (lambda d: d.update(schema="something"), "expected 'qdp-eval'"),
    (lambda d: d.update(schema_version=2), "newer qdp"),
    (lambda d: d.update(schema_version=0), "rerun the evaluation"),
    (lambda d: d.pop("per_skill"), "'per_skill' is missing"),
    (lambda d: d["per_skill"].pop("insert"), "no entry for skill 'insert'"),
    (lambda d: d["per_skill"]["grasp"].update(mean=1.4), "per_skill.grasp.mean = 1.4 is not a success rate"),
    (lambda d: d["task_success"].update(std="big"), "task_success.std must be a number"),
])
def test_bad_results_name_file_problem_and_fix(tmp_path: Path, mutate, expect):
    d = fabricate_result("QDP", "qdp", ROWS[3][2], rollouts=4, repetitions=2)
    mutate(d)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))
    with pytest.raises(ResultsError, match="bad.json") as ei:
        load_results([p])
    assert expect in str(ei.value)


def test_unreadable_inputs(tmp_path: Path):
    with pytest.raises(ResultsError, match="no such file"):
        load_results([tmp_path / "missing.json"])
    (tmp_path / "trunc.json").write_text('{"schema": "qdp-eval", "schema_')
    with pytest.raises(ResultsError, match="trunc.json: not valid JSON.*rerun"):
        load_results([tmp_path / "trunc.json"])
    with pytest.raises(ResultsError, match="is a folder"):
        load_results([tmp_path])
    with pytest.raises(ResultsError, match="no results files given"):
        load_results([])


# ------------------------------------------------------------------------ the table
def test_table_order_content_and_bold(results_dir: Path):
    rows = load_results(sorted(results_dir.glob("*.json")))
    table = paper_table(rows, paper=False)
    lines = _lines(table)
    labels = [ln.split("|")[1].strip() for ln in lines[1:]]
    assert labels == ["BC", "DP3", "QDP", "QDP w/o query", "QDP v/ order", "QDP v/ tabletop", "Expert"]
    assert lines[0].split("|")[2:7] == [" *stabilize* ", " *grasp* ", " *insert* ", " *screw* ", " *one_leg task* "]

    by = {r["label"]: r for r in rows}
    cells = {ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[2:-1]] for ln in lines[1:]}
    q = by["QDP"]["per_skill"]["insert"]
    expected = f"{q['mean']:.2f} ± {q['std']:.2f}"
    assert cells["QDP"][2].strip("*") == expected
    assert cells["QDP v/ order"][0] == "—"                  # stabilize not attempted
    assert cells["QDP v/ tabletop"][3] == "—"               # screw not attempted
    # bold: best of each column over methods + ablations only (not the expert, not breakdowns)
    for j, skill in enumerate(SKILLS):
        block = {k: by[k]["per_skill"][skill] for k in ("BC", "DP3", "QDP", "QDP w/o query")}
        best = max(block, key=lambda k: (round(block[k]["mean"], 2), -round(block[k]["std"], 2)))
        assert cells[best][j].startswith("**"), (skill, best, cells)
        assert sum(cells[k][j].startswith("**") for k in block) >= 1
        assert not cells["Expert"][j].startswith("**")
        assert not cells["QDP v/ tabletop"][j].startswith("**")
    assert cells["QDP"][2].startswith("**") and not cells["QDP w/o query"][2].startswith("**")
    assert "chained" in table and "5 repetitions × 20 roll-outs" in table


def test_paper_numbers_and_their_bolding(results_dir: Path):
    rows = load_results(sorted(results_dir.glob("*.json")))
    table = paper_table(rows, paper=True, command="qdp report table results/eval/*.json")
    assert "Made by `qdp report table results/eval/*.json`" in table
    paper_part = table.split("The paper's Table 1")[1]
    pl = {ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[2:-1]] for ln in _lines(paper_part)[1:]}
    assert list(pl) == ["BC", "DP3", "QDP", "QDP w/o query", "QDP v/ order", "QDP v/ tabletop"]
    # bold is the best among the rows shown (no w/o rot-inv row here, so QDP's grasp wins)
    assert pl["QDP"] == ["0.95 ± 0.06", "**0.64 ± 0.14**", "**0.59 ± 0.09**", "**0.80 ± 0.03**", "0.32"]
    assert pl["QDP v/ order"][0] == "—" and pl["BC"][4] == "—"


def test_full_paper_block_bolds_as_the_paper():
    """Fed the paper's own numbers, the bold rule marks exactly the cells the paper bolds."""
    rows = []
    for key, vals in reports.PAPER_TABLE1.items():
        label = reports._ROW_LABEL[key]
        per = {s: ({"mean": v[0], "std": v[1]} if v else {"mean": None, "std": None}) for s, v in vals.items()}
        rows.append({"name": key, "label": label, "furniture": "one_leg", "skills": SKILLS, "per_skill": per,
                     "task_success": {"mean": None, "std": None}})
    cells = {ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[2:-1]] for ln in _lines(paper_table(rows, paper=False))[1:]}
    bold = {(k, j) for k, v in cells.items() for j, c in enumerate(v) if c.startswith("**")}
    assert bold == {("QDP w/o query", 0), ("QDP w/o rot-inv", 1), ("QDP", 2), ("QDP", 3)}


def test_table_rejects_duplicates_and_mixed_furniture(tmp_path: Path):
    a = fabricate_result("QDP", "qdp", ROWS[3][2], rollouts=3, repetitions=2)
    b = dict(a, name="qdp_step2000")
    c = fabricate_result("BC", "bc", ROWS[1][2], rollouts=3, repetitions=2, furniture="square_table")
    for n, d in (("a", a), ("b", b), ("c", c)):
        (tmp_path / f"{n}.json").write_text(json.dumps(d))
    with pytest.raises(ResultsError, match="same table row.*a.json.*b.json"):
        paper_table(load_results([tmp_path / "a.json", tmp_path / "b.json"]))
    with pytest.raises(ResultsError, match="mix furniture"):
        paper_table(load_results([tmp_path / "a.json", tmp_path / "c.json"]))


def test_row_matching_by_policy_and_breakdown():
    assert reports.row_key({"label": "QDP w/o rot-inv"}) == "qdp_wo_rotinv"
    assert reports.row_key({"label": "whatever", "name": "qdp_a"}) == "qdp_a"
    assert reports.row_key({"label": "mine", "name": "x", "policy": "qdp", "breakdown": "shape"}) == "qdp_v_shape"
    assert reports.row_key({"label": "Expert", "name": "expert", "policy": "expert"}) is None


def test_write_table_and_splice(results_dir: Path, tmp_path: Path):
    rows = load_results(sorted(results_dir.glob("*.json")))
    out = write_table(rows, tmp_path / "out" / "table.md")
    assert out.read_text() == paper_table(rows)
    readme = tmp_path / "README.md"
    readme.write_text("# title\n\nintro\n<!-- eval-table:start -->\nold table\n<!-- eval-table:end -->\n\nrest\n")
    splice_readme(readme, "eval-table", "NEW TABLE\n")
    txt = readme.read_text()
    assert "old table" not in txt
    assert txt == "# title\n\nintro\n<!-- eval-table:start -->\n\nNEW TABLE\n\n<!-- eval-table:end -->\n\nrest\n"
    splice_readme(readme, "eval-table", "NEWER")          # idempotent on the markers
    assert readme.read_text().count("<!-- eval-table:start -->") == 1 and "NEWER" in readme.read_text()
    assert "NEW TABLE" not in readme.read_text()
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


@pytest.mark.parametrize("content, expect", [
    ("no markers here\n", "<!-- eval-table:start --> and <!-- eval-table:end --> not found"),
    ("<!-- eval-table:start -->\nx\n", "<!-- eval-table:end --> not found"),
    ("<!-- eval-table:end -->\n<!-- eval-table:start -->\n", "comes before"),
    ("<!-- eval-table:start -->\n<!-- eval-table:start -->\n<!-- eval-table:end -->\n", "each must occur once"),
])
def test_splice_errors_leave_file_alone(tmp_path: Path, content, expect):
    readme = tmp_path / "README.md"
    readme.write_text(content)
    with pytest.raises(ResultsError, match="README.md") as ei:
        splice_readme(readme, "eval-table", "T")
    assert expect in str(ei.value)
    assert readme.read_text() == content
    with pytest.raises(ResultsError, match="no such file"):
        splice_readme(tmp_path / "nope.md", "eval-table", "T")


# ------------------------------------------------------------------------ figures
def _fabricate_curves() -> dict:
    final = {"QDP": [0.97, 0.85, 0.8, 0.9], "QDP-A": [0.96, 0.8, 0.6, 0.75],
             "DP3": [0.85, 0.5, 0.15, 0.3], "BC": [0.9, 0.4, 0.05, 0.15]}
    series = {}
    for name, fin in final.items():
        pts = []
        for k, step in enumerate([500, 1000, 1500, 2000, 2500, 3000]):
            g = 1 - np.exp(-(k + 1) / (1.5 if name.startswith("QDP") else 2.5))
            ps = {s: {"mean": float(f * g), "std": float(0.03 + 0.05 * (1 - g))} for s, f in zip(SKILLS, fin)}
            pts.append({"training_step": step, "per_skill": ps,
                        "task_success": {"mean": float(np.prod(fin) * g ** 4), "std": 0.04}})
        series[name] = pts
    return {"schema": "qdp-curves", "schema_version": 1, "furniture": "one_leg", "series": series}


def test_sankey_flows_match_the_results():
    r = fabricate_result("QDP", "qdp", ROWS[3][2], rollouts=30, repetitions=5, seed=3)
    fl = plots.sankey_flows(r, max_episodes=100)
    assert fl["episodes"] == 100 and fl["entered"]["start"] == 100
    fails = sum(n for f in fl["failed"].values() for n in f.values())
    assert fl["assembled"] + fails == 100
    eps = r["episodes"][:100]
    assert fl["assembled"] == sum(e["success"] for e in eps)
    for s in SKILLS:
        o = [x for e in eps for x in e["outcomes"] if x["skill"] == s]
        assert fl["entered"][s] == len(o) and fl["passed"][s] == sum(x["success"] for x in o)
        for c in ("pose_estimation", "manipulation"):
            assert fl["failed"][s].get(c, 0) == sum(x["cause"] == c for x in o)
    # the order breakdown never attempts stabilize: the stage is skipped, not failed
    o = plots.sankey_flows(fabricate_result("QDP v/ order", "o", ROWS[6][2], rollouts=10, repetitions=2))
    assert o["entered"]["stabilize"] == 0 and o["skipped"]["stabilize"] == 20 and o["failed"]["stabilize"] == {}
    # an episode that stops after a success without finishing is a time-out at the next stage
    t = fabricate_result("QDP", "qdp", ROWS[3][2], rollouts=2, repetitions=1)
    t["episodes"] = [{"seed": 0, "repetition": 0, "success": False, "steps": 90,
                      "outcomes": [{"skill": "stabilize", "success": True, "steps": 50, "cause": None}]}]
    assert plots.sankey_flows(t)["failed"]["grasp"] == {"timeout": 1}


# ------------------------------------------------------------------------ CLI
def _cli(argv: list[str]) -> int:
    from qdp.cli import report

    p = argparse.ArgumentParser(prog="qdp")
    sub = p.add_subparsers(dest="command", required=True)
    report.register(sub)
    args = p.parse_args(argv)
    return args.func(args)


def test_cli_table_curves_sankey(results_dir: Path, tmp_path: Path, capsys):
    files = [str(p) for p in sorted(results_dir.glob("*.json"))]
    readme = tmp_path / "README.md"
    readme.write_text("a\n<!-- eval-table:start -->\n<!-- eval-table:end -->\nb\n")
    out = tmp_path / "t.md"
    assert _cli(["report", "table", *files, "--out", str(out), "--readme", str(readme)]) == 0
    printed = capsys.readouterr().out
    assert "| QDP |" in out.read_text()
    assert "qdp report table" in readme.read_text() and "| BC |" in readme.read_text()
    assert str(out) in printed
    cj = tmp_path / "curves.json"
    cj.write_text(json.dumps(_fabricate_curves()))
    assert _cli(["report", "curves", str(cj), "--out", str(tmp_path / "c.png")]) == 0
    assert Image.open(tmp_path / "c.png").size[0] > 1000
    assert _cli(["report", "sankey", str(results_dir / "qdp.json"), "--out", str(tmp_path / "s.png"),
                 "--html"]) == 0
    assert (tmp_path / "s.png").exists() and (tmp_path / "s.html").exists()
    with pytest.raises(ResultsError, match="learning-curves file"):
        _cli(["report", "table", str(cj)])


def test_a_carried_row_key_decides_over_the_label():
    assert reports.row_key({"label": "QDP w/o rot-inv", "row": None}) is None
    assert reports.row_key({"label": "my run", "name": "x", "row": "qdp_wo_query"}) == "qdp_wo_query"
    bad = fabricate_result("QDP", "qdp", ROWS[3][2])
    bad["row"] = "qdp_v_gravity"
    with pytest.raises(ResultsError, match="'row' is 'qdp_v_gravity'"):
        reports.validate_result(bad, "x.json")


def test_rows_of_another_simulator_version_are_marked(tmp_path: Path):
    import qdp

    a = fabricate_result("QDP", "qdp", ROWS[3][2])
    b = fabricate_result("BC", "bc", ROWS[1][2], policy="bc")
    a["provenance"] = {"sim_version": qdp.SIM_VERSION}
    b["provenance"] = {"sim_version": "qdp-mujoco-0"}
    text = paper_table([a, b], paper=False)
    labels = [ln.split("|")[1].strip() for ln in _lines(text)[1:] if ln.startswith("|")]
    assert "BC†" in labels and "QDP" in labels
    assert f"†: made with another simulator version (qdp-mujoco-0) than the other rows ({qdp.SIM_VERSION})" in text
    b["provenance"] = a["provenance"]
    assert "†" not in paper_table([a, b], paper=False)
