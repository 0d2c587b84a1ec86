"""What a person looks at after ``qdp eval``: the paper's Table 1 as Markdown, spliced into a README.

Input is the results JSON ``qdp eval`` writes per evaluated row (schema ``"qdp-eval"``, version 1)::

    {"schema": "qdp-eval", "schema_version": 1, "name": "qdp", "label": "QDP", "row": "qdp" | null,
     "policy": "qdp",
     "furniture": "one_leg", "randomness": "med", "breakdown": null | "shape" | "order" | "tabletop",
     "rollouts": 50, "repetitions": 5, "training_step": 3000 | null,
     "skills": ["stabilize", "grasp", "insert", "screw"],
     "per_skill": {skill: {"mean": 0.98 | null, "std": 0.02 | null, "per_repetition": [...],
                           "attempts": 250, "successes": 245}},
     "task_success": {"mean": .., "std": .., "per_repetition": [...]},
     "failure_causes": {skill: {"pose_estimation": 3, "manipulation": 5, ...}},
     "episode_length": {"median": .., "mean": ..},
     "episodes": [{"seed", "repetition", "success", "steps",
                   "outcomes": [{"skill", "success", "steps", "cause"}]}],
     "provenance": {"sim_version", "git_commit", "models": {name: {"path", "sha256"}}}}

``row`` is the Table 1 row the result fills (a key of :data:`ROWS`, or null for a row of its
own); results written before it existed are matched on their name and label (:func:`row_key`).
Rows whose ``provenance.sim_version`` differs from the others' are marked in the table.

Rates are fractions in ``[0, 1]``; per-skill rates are chained (success given that the previous
skill succeeded); a skill never attempted (e.g. *stabilize* in the order breakdown, where the
tabletop starts fixed) has ``mean: null`` and shows as "—".

Learning curves (schema ``"qdp-curves"``) are validated here too, by :func:`load_curves`, and
drawn by :mod:`qdp.evaluation.plots`.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Iterable
from pathlib import Path

from qdp.assembly.skills import Skill
import qdp

SCHEMA = "qdp-eval"
CURVES_SCHEMA = "qdp-curves"
SCHEMA_VERSION = 1
SKILL_ORDER = tuple(s.name.lower() for s in Skill)
"""Column order of the paper's Table 1; skills of other tasks are appended in input order."""

DASH = "—"

# Row keys in the paper's order, with the label shown and the block (0: methods, 1: ablations,
# 2: breakdowns). Bold marks the best of each column over blocks 0 and 1, as the paper does.
ROWS: tuple[tuple[str, str, int], ...] = (
    ("bc", "BC", 0),
    ("dp3", "DP3", 0),
    ("qdp", "QDP", 0),
    ("qdp_wo_query", "QDP w/o query", 1),
    ("qdp_wo_rotinv", "QDP w/o rot-inv", 1),
    ("qdp_a", "QDP-A", 1),
    ("qdp_v_shape", "QDP v/ shape", 2),
    ("qdp_v_order", "QDP v/ order", 2),
    ("qdp_v_tabletop", "QDP v/ tabletop", 2),
)
ROW_KEYS = tuple(key for key, _, _ in ROWS)
_ROW_INDEX = {key: i for i, (key, _, _) in enumerate(ROWS)}
_ROW_LABEL = {key: label for key, label, _ in ROWS}
_ROW_BLOCK = {key: block for key, _, block in ROWS}

# The paper's own numbers: Table 1 ("Success rate of low-level ablations") of
# /work/shared/paper/qdp_paper.tex, also transcribed in /work/shared/REFERENCE.md
# (FurnitureSim in Isaac Gym, one_leg, Medium randomness, 5 evaluations x 50 roll-outs).
# (mean, std) per skill; None where the paper prints "---". The task-success figure is the
# text's "overall success rate of QDP in performing the One Leg task in simulation is 32%"
# (no spread given); the paper gives no task success for the other rows and has no QDP-A row
# in the table (QDP-A appears only in its learning curves, Fig. 3).
PAPER_TABLE1: dict[str, dict[str, tuple[float, float] | None]] = {
    "bc": {"stabilize": (0.92, 0.04), "grasp": (0.41, 0.14), "insert": (0.00, 0.01), "screw": (0.08, 0.09)},
    "dp3": {"stabilize": (0.83, 0.10), "grasp": (0.47, 0.02), "insert": (0.09, 0.11), "screw": (0.17, 0.03)},
    "qdp": {"stabilize": (0.95, 0.06), "grasp": (0.64, 0.14), "insert": (0.59, 0.09), "screw": (0.80, 0.03)},
    "qdp_wo_query": {"stabilize": (0.96, 0.03), "grasp": (0.60, 0.10), "insert": (0.06, 0.05),
                     "screw": (0.33, 0.09)},
    "qdp_wo_rotinv": {"stabilize": (0.96, 0.05), "grasp": (0.70, 0.08), "insert": (0.50, 0.08),
                      "screw": (0.42, 0.13)},
    "qdp_v_shape": {"stabilize": (0.95, 0.04), "grasp": (0.56, 0.11), "insert": (0.56, 0.12),
                    "screw": (0.76, 0.10)},
    "qdp_v_order": {"stabilize": None, "grasp": (0.38, 0.07), "insert": (0.28, 0.13), "screw": (0.62, 0.10)},
    "qdp_v_tabletop": {"stabilize": (0.88, 0.08), "grasp": (0.68, 0.08), "insert": (0.46, 0.11), "screw": None},
}
PAPER_TASK_SUCCESS: dict[str, tuple[float, float | None]] = {"qdp": (0.32, None)}


class ResultsError(ValueError):
    """A results or curves file that cannot be used; the message names the file and the fix."""


# ----------------------------------------------------------------------------- loading
def _check_rate(obj, where: str, problems: list[str], allow_null: bool = True) -> None:
    if not isinstance(obj, dict):
        problems.append(f"{where} must be an object with 'mean' and 'std', got {type(obj).__name__}")
        return
    for k in ("mean", "std"):
        if k not in obj:
            problems.append(f"{where} has no '{k}'")
            continue
        v = obj[k]
        if v is None:
            if not allow_null:
                problems.append(f"{where}.{k} is null")
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            problems.append(f"{where}.{k} must be a number or null, got {v!r}")
        elif k == "mean" and not 0.0 <= v <= 1.0:
            problems.append(f"{where}.mean = {v!r} is not a success rate in [0, 1]")
        elif k == "std" and v < 0:
            problems.append(f"{where}.std = {v!r} is negative")


def _read_json(path: Path, what: str, schema: str):
    if not path.exists():
        raise ResultsError(f"{path}: no such file; pass the {what} JSON written by "
                           f"{'qdp eval' if schema == SCHEMA else 'the learning-curve evaluation'}")
    if path.is_dir():
        raise ResultsError(f"{path} is a folder; pass the JSON files inside it (e.g. {path}/*.json)")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ResultsError(f"{path}: not valid JSON ({e}); the file is probably truncated or hand-edited, "
                           f"rerun the evaluation that wrote it") from None
    except UnicodeDecodeError:
        raise ResultsError(f"{path}: not a text file; pass a {what} JSON") from None
    if not isinstance(data, dict):
        raise ResultsError(f"{path}: expected a JSON object with \"schema\": \"{schema}\", "
                           f"got a {type(data).__name__}")
    got = data.get("schema")
    if got != schema:
        hint = (" (that is a learning-curves file: draw it with `qdp report curves`)" if got == CURVES_SCHEMA
                else " (that is a results file of one row: use `qdp report table` or `qdp report sankey`)"
                if got == SCHEMA else "")
        raise ResultsError(f"{path}: \"schema\" is {got!r}, expected {schema!r}{hint}")
    ver = data.get("schema_version")
    if ver != SCHEMA_VERSION:
        if isinstance(ver, int) and not isinstance(ver, bool) and ver > SCHEMA_VERSION:
            fix = "it was written by a newer qdp: upgrade qdp to read it"
        else:
            fix = f"this qdp reads version {SCHEMA_VERSION}: rerun the evaluation with this qdp to rewrite it"
        raise ResultsError(f"{path}: \"schema_version\" is {ver!r}; {fix}")
    return data


def _skill_problems(per_skill, skills, where: str, problems: list[str]) -> None:
    if not isinstance(per_skill, dict):
        problems.append(f"{where} must be an object keyed by skill")
        return
    for s in skills:
        if s not in per_skill:
            problems.append(f"{where} has no entry for skill {s!r}")
        else:
            _check_rate(per_skill[s], f"{where}.{s}", problems)


def validate_result(data: dict, source: str = "<result>") -> None:
    """Raise :class:`ResultsError` listing every problem of a ``qdp-eval`` results dict."""
    problems: list[str] = []
    for k in ("name", "label", "furniture"):
        if not isinstance(data.get(k), str) or not data.get(k):
            problems.append(f"'{k}' must be a non-empty string")
    skills = data.get("skills")
    if not isinstance(skills, list) or not skills or not all(isinstance(s, str) for s in skills):
        problems.append("'skills' must be a non-empty list of skill names")
        skills = []
    if "per_skill" not in data:
        problems.append("'per_skill' is missing")
    else:
        _skill_problems(data["per_skill"], skills, "per_skill", problems)
    if "task_success" not in data:
        problems.append("'task_success' is missing")
    else:
        _check_rate(data["task_success"], "task_success", problems)
    eps = data.get("episodes")
    if eps is not None and not isinstance(eps, list):
        problems.append("'episodes' must be a list")
    if "row" in data and data["row"] is not None and data["row"] not in ROW_KEYS:
        problems.append(f"'row' is {data['row']!r}, not one of the table's rows {list(ROW_KEYS)} (or null)")
    if problems:
        raise ResultsError(f"{source}: not a usable qdp-eval results file: " + "; ".join(problems)
                           + ". Rerun `qdp eval` to rewrite it (do not edit results by hand).")


def load_results(paths: Iterable[str | Path]) -> list[dict]:
    """Read and validate ``qdp-eval`` results files (read only; nothing is written).

    Returns one dict per file, as stored, plus ``"_source"`` (the path as a string) so later
    errors can name the file. Raises :class:`ResultsError` (a ``ValueError``) naming the file,
    what is wrong and what to do, for a missing file, bad JSON, another schema or version, or
    missing/ill-typed fields.
    """
    rows = []
    paths = list(paths)
    if not paths:
        raise ResultsError("no results files given; pass the JSON files `qdp eval` wrote, "
                           "e.g. results/eval/one_leg_med/*.json")
    for p in paths:
        p = Path(p)
        data = _read_json(p, "results", SCHEMA)
        validate_result(data, str(p))
        rows.append({**data, "_source": str(p)})
    return rows


def load_curves(path: str | Path) -> dict:
    """Read and validate a ``qdp-curves`` learning-curves file (read only).

    ``series`` maps a method label to a list of points ``{"training_step": int,
    "per_skill": {skill: {"mean", "std"}}, "task_success": {"mean", "std"}}``.
    """
    p = Path(path)
    data = _read_json(p, "learning-curves", CURVES_SCHEMA)
    validate_curves(data, str(p))
    return data


def validate_curves(data: dict, source: str = "<curves>") -> None:
    """Raise :class:`ResultsError` listing every problem of a ``qdp-curves`` dict."""
    problems: list[str] = []
    series = data.get("series")
    if not isinstance(series, dict) or not series:
        problems.append("'series' must be a non-empty object mapping a method label to its points")
        series = {}
    for name, pts in series.items():
        if not isinstance(pts, list) or not pts:
            problems.append(f"series {name!r} must be a non-empty list of points")
            continue
        for i, pt in enumerate(pts):
            where = f"series {name!r} point {i}"
            if not isinstance(pt, dict):
                problems.append(f"{where} must be an object")
                continue
            st = pt.get("training_step")
            if isinstance(st, bool) or not isinstance(st, (int, float)) or st < 0:
                problems.append(f"{where}: 'training_step' must be a non-negative number, got {st!r}")
            ps = pt.get("per_skill")
            if not isinstance(ps, dict):
                problems.append(f"{where}: 'per_skill' must be an object keyed by skill")
            else:
                for s, v in ps.items():
                    _check_rate(v, f"{where}.per_skill.{s}", problems)
            if "task_success" in pt:
                _check_rate(pt["task_success"], f"{where}.task_success", problems)
    if problems:
        raise ResultsError(f"{source}: not a usable qdp-curves file: " + "; ".join(problems[:12])
                           + (f"; and {len(problems) - 12} more" if len(problems) > 12 else "")
                           + ". Rewrite it with the learning-curve evaluation.")


# ----------------------------------------------------------------------------- the table
def _norm(s: str) -> str:
    return re.sub(r"[^a-z0-9]+", "", s.lower())


_ALIASES = {
    "bc": "bc", "dp3": "dp3", "qdp": "qdp",
    "qdpwoquery": "qdp_wo_query", "qdpnoquery": "qdp_wo_query",
    "qdpworotinv": "qdp_wo_rotinv", "qdpnorotinv": "qdp_wo_rotinv", "qdpquat": "qdp_wo_rotinv",
    "qdpa": "qdp_a",
    "qdpvshape": "qdp_v_shape", "qdpshape": "qdp_v_shape",
    "qdpvorder": "qdp_v_order", "qdporder": "qdp_v_order",
    "qdpvtabletop": "qdp_v_tabletop", "qdptabletop": "qdp_v_tabletop",
}


def row_key(row: dict) -> str | None:
    """The paper row a result belongs to (``"qdp"``, ``"qdp_wo_query"``, ...), or ``None``.

    The key the result carries (``"row"``, written by ``qdp eval``) decides. Only results written
    before that key existed are matched the old way: on the label, then the name (case, spaces
    and punctuation ignored: ``"QDP w/o rot-inv"``, ``"qdp_wo_rotinv"``), then on policy +
    breakdown (``policy "qdp"``, ``breakdown "shape"`` is *QDP v/ shape*). A row of another
    policy (e.g. the scripted expert) is ``None``.
    """
    if "row" in row:
        return row["row"]
    for field in ("label", "name"):
        v = row.get(field)
        if isinstance(v, str) and _norm(v) in _ALIASES:
            return _ALIASES[_norm(v)]
    pol, brk = row.get("policy"), row.get("breakdown")
    if isinstance(pol, str) and _norm(pol) == "qdp" and isinstance(brk, str):
        return _ALIASES.get("qdpv" + _norm(brk))
    return None


def _skills_of(rows: list[dict]) -> list[str]:
    skills = [s for s in SKILL_ORDER if any(s in r["skills"] for r in rows)]
    for r in rows:
        skills += [s for s in r["skills"] if s not in skills]
    return skills


def _order(rows: list[dict]) -> list[dict]:
    known, extra, seen = [], [], {}
    for r in rows:
        k = row_key(r)
        ident = k or _norm(r.get("label", "")) or _norm(r.get("name", ""))
        if ident in seen:
            raise ResultsError(
                f"two results files are the same table row {r.get('label')!r}: {seen[ident]} and "
                f"{r.get('_source', '<result>')}; pass only one of them (e.g. the final training step)")
        seen[ident] = r.get("_source", "<result>")
        (known if k else extra).append(r)
    known.sort(key=lambda r: _ROW_INDEX[row_key(r)])
    return known + extra


def _fmt(rate: dict | tuple | None) -> str:
    if rate is None:
        return DASH
    m, s = (rate.get("mean"), rate.get("std")) if isinstance(rate, dict) else rate
    if m is None:
        return DASH
    return f"{m:.2f}" if s is None else f"{m:.2f} ± {s:.2f}"


def _rank(rate) -> tuple | None:
    """Bold ordering: higher rounded mean, then lower rounded std (the paper bolds stabilize
    0.96 ± 0.03 over 0.96 ± 0.05)."""
    if rate is None:
        return None
    m, s = (rate.get("mean"), rate.get("std")) if isinstance(rate, dict) else rate
    if m is None:
        return None
    return round(m, 2), -round(s or 0.0, 2)


def _markdown(header: list[str], body: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + [":---:"] * (len(header) - 1)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in body]
    return "\n".join(lines)


def _table(entries: list[tuple[str, int | None, dict, object]], skills: list[str], task_col: str) -> str:
    """entries: (label, block or None for extra rows, {skill: rate}, task rate)."""
    cols = skills + [task_col]
    cells = [[e[2].get(s) for s in skills] + [e[3]] for e in entries]
    bold = set()
    for j in range(len(cols)):
        ranked = [(_rank(cells[i][j]), i) for i, e in enumerate(entries) if e[1] in (0, 1)]
        ranked = [(r, i) for r, i in ranked if r is not None]
        if len(ranked) >= 2:
            best = max(r for r, _ in ranked)
            bold |= {(i, j) for r, i in ranked if r == best}
    body = []
    for i, e in enumerate(entries):
        row = [e[0]]
        for j in range(len(cols)):
            t = _fmt(cells[i][j])
            row.append(f"**{t}**" if (i, j) in bold and t != DASH else t)
        body.append(row)
    return _markdown(["Method"] + [f"*{c}*" for c in cols], body)


def _protocol(rows: list[dict]) -> str:
    def span(key):
        vals = sorted({r.get(key) for r in rows if r.get(key) is not None})
        return "/".join(str(v) for v in vals) if vals else "?"

    furn = span("furniture")
    return (f"{furn}, randomness {span('randomness')}; mean ± std over {span('repetitions')} repetitions × "
            f"{span('rollouts')} roll-outs; per-skill success is chained (given the previous skill "
            f"succeeded); {DASH}: skill not attempted in that setting"
            + ("; **bold**: best of each column over the methods and ablations." if any(row_key(r) for r in rows)
               else " (rows outside the paper's: nothing in bold)."))


def sim_version_of(row: dict) -> str | None:
    """The simulator version a result was made with (None: written before versions were recorded)."""
    prov = row.get("provenance")
    return prov.get("sim_version") if isinstance(prov, dict) else None


def sim_version_marks(rows: list[dict]) -> tuple[list[str], str | None]:
    """``(mark per row, footnote)``: when the rows were made with different simulator versions,
    each row not made with the reference version (the running simulator's, when some row has it,
    else the most common) gets ``†`` and the footnote says which version made which; else no marks."""
    vers = [sim_version_of(r) for r in rows]
    if len(set(vers)) <= 1:
        return [""] * len(rows), None
    ref = qdp.SIM_VERSION if qdp.SIM_VERSION in vers else max(set(vers), key=lambda v: (vers.count(v), str(v)))
    marks = ["" if v == ref else "†" for v in vers]
    other = sorted({str(v) if v is not None else "unrecorded (made before versions were recorded)"
                    for v in vers if v != ref})
    note = (f"†: made with another simulator version ({'; '.join(other)}) than the other rows ({ref}); "
            f"its numbers are not comparable with theirs — rerun it with this qdp.")
    return marks, note


def paper_table(rows: list[dict], paper: bool = True, command: str | None = None) -> str:
    """The paper's Table 1 as Markdown, from validated results rows (:func:`load_results`).

    Rows in the paper's order — BC, DP3, QDP; QDP w/o query, QDP w/o rot-inv, QDP-A; QDP v/
    shape, v/ order, v/ tabletop — those absent from ``rows`` left out, rows of other policies
    (e.g. the expert) appended in input order. Cells ``"0.95 ± 0.06"``, ``"—"`` for a skill
    not attempted; the best of each column over the first two blocks in bold (ties: lower
    std, then all). A last column gives whole-task success. With ``paper`` a second table
    gives the paper's own numbers for the same rows (:data:`PAPER_TABLE1`). ``command``, when
    given, is shown under the table as the command that made it.

    Raises :class:`ResultsError` when two results are the same row or the rows mix furniture.
    """
    if not rows:
        raise ResultsError("no results rows to tabulate; pass at least one results file")
    furn = sorted({r["furniture"] for r in rows})
    if len(furn) > 1:
        srcs = ", ".join(f"{r.get('_source', r['name'])} ({r['furniture']})" for r in rows)
        raise ResultsError(f"the results mix furniture {furn}: {srcs}; make one table per furniture")
    rows = _order(rows)
    skills = _skills_of(rows)
    task_col = f"{furn[0]} task"
    marks, sim_note = sim_version_marks(rows)
    entries = []
    for r, mark in zip(rows, marks):
        k = row_key(r)
        label = (_ROW_LABEL[k] if k else r["label"]) + mark
        entries.append((label, _ROW_BLOCK[k] if k else None, {s: r["per_skill"].get(s) for s in skills},
                        r["task_success"]))
    out = [_table(entries, skills, task_col), "", _protocol(rows)]
    if sim_note:
        out += ["", sim_note]
    if command:
        out += ["", f"Made by `{command}`."]
    prows = [row_key(r) for r in rows if row_key(r) in PAPER_TABLE1]
    if paper and prows:
        pentries = [(_ROW_LABEL[k], _ROW_BLOCK[k], PAPER_TABLE1[k], PAPER_TASK_SUCCESS.get(k)) for k in prows]
        out += ["", ("The paper's Table 1 for the same rows (FurnitureSim in Isaac Gym, one_leg, Medium "
                     "randomness, 5 × 50 roll-outs; its task success is given for QDP only):"), "",
                _table(pentries, [s for s in skills if s in SKILL_ORDER], "one_leg task")]
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------- writing
def _write_atomic(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        if path.exists():
            os.chmod(tmp, path.stat().st_mode & 0o7777)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_table(rows: list[dict], path: str | Path, paper: bool = True, command: str | None = None) -> Path:
    """Write :func:`paper_table` to ``path`` (through a temporary file and a rename)."""
    return _write_atomic(Path(path), paper_table(rows, paper=paper, command=command))


def splice_readme(readme_path: str | Path, marker: str, text: str) -> Path:
    """Replace what lies between ``<!-- marker:start -->`` and ``<!-- marker:end -->`` in a file.

    The markers stay; everything between them becomes ``text`` (with a blank line either side).
    The file is rewritten atomically and only when both markers occur exactly once, start
    before end; otherwise :class:`ResultsError` says which marker to add or remove.
    """
    p = Path(readme_path)
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", marker):
        raise ResultsError(f"marker {marker!r} must be letters, digits, '-', '_' or '.'")
    if not p.is_file():
        raise ResultsError(f"{p}: no such file to splice the table into; pass an existing README")
    src = p.read_text()
    start, end = f"<!-- {marker}:start -->", f"<!-- {marker}:end -->"
    ns, ne = src.count(start), src.count(end)
    if ns != 1 or ne != 1:
        what = []
        if ns == 0 or ne == 0:
            missing = [m for m, n in ((start, ns), (end, ne)) if n == 0]
            what.append(f"{' and '.join(missing)} not found")
        if ns > 1 or ne > 1:
            what.append(f"{start} occurs {ns}×, {end} {ne}× (each must occur once)")
        raise ResultsError(f"{p}: {'; '.join(what)}. Put the two lines\n  {start}\n  {end}\n"
                           f"where the table should go, then rerun.")
    i, j = src.index(start), src.index(end)
    if j < i:
        raise ResultsError(f"{p}: {end} comes before {start}; swap them")
    new = src[: i + len(start)] + "\n\n" + text.strip("\n") + "\n\n" + src[j:]
    if new != src:
        _write_atomic(p, new)
    return p
