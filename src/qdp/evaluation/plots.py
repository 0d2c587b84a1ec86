"""Figures of the paper's evaluation, drawn with matplotlib (Agg, no display needed): the learning
curves of its Fig. 3 and the Sankey diagram of its Fig. 7.

- :func:`learning_curves_png`: per-skill success rate (and whole-task success) against
  training step, one panel each, one line per method with a ±1 std band, shared legend.
- :func:`sankey_flows` / :func:`sankey_png` / :func:`sankey_html`: success and failure flows
  of up to 100 roll-outs through the stages start → skills → assembled, failures branching off
  at the stage where they happen, split by cause (pose estimation, manipulation, simulation
  unstable, time-out).

Inputs are the ``qdp-curves`` and ``qdp-eval`` dicts of :mod:`qdp.evaluation.reports`. Figures
are built on :class:`matplotlib.figure.Figure` with the Agg canvas, never through ``pyplot``,
so plotting neither needs a display nor touches global backend state.
"""

from __future__ import annotations

import html
import math
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle
from matplotlib.ticker import FuncFormatter, MaxNLocator

from qdp.common.files import atomic_path, write_text_atomic
from qdp.evaluation.reports import (
    SKILL_ORDER,
    ResultsError,
    validate_curves,
    validate_result,
)

# Okabe-Ito-like palette, safe for colour-blind readers; series keep fixed colours by name.
SERIES_COLORS = {
    "QDP": (0, 114, 178), "QDP-A": (230, 159, 0), "DP3": (0, 158, 115), "BC": (204, 121, 167),
}
_EXTRA_COLORS = [(213, 94, 0), (86, 180, 233), (120, 120, 120), (240, 228, 66), (0, 0, 0)]
SERIES_MARKERS = {"QDP": "o", "QDP-A": "s", "DP3": "^", "BC": "D"}
_MARKERS = ("o", "s", "^", "D", "v")

CAUSE_COLORS = {
    "pose_estimation": (230, 159, 0),
    "manipulation": (213, 94, 0),
    "sim_unstable": (117, 112, 179),
    "timeout": (150, 150, 150),
    "unspecified": (96, 96, 96),
}
CAUSE_LABELS = {
    "pose_estimation": "pose estimation", "manipulation": "manipulation", "sim_unstable": "sim. unstable",
    "timeout": "time-out (not reached)", "unspecified": "cause not recorded",
}
W_SANKEY = 1500
"""Width of the Sankey PNG in pixels; its height grows with the tallest stack of failures."""
FLOW_COLOR = (110, 165, 215)
DONE_COLOR = (0, 158, 115)
SKIP_COLOR = (200, 200, 200)
NODE_COLOR = (70, 70, 70)
GRID = (228, 228, 228)
AXIS = (60, 60, 60)
TEXT = (25, 25, 25)
NOTE = (90, 90, 90)
DPI = 100  # figure sizes below are in pixels / DPI


def _c(rgb, alpha: float | None = None):
    """An ``(r, g, b)`` 0-255 colour as matplotlib's 0-1 tuple."""
    t = tuple(v / 255 for v in rgb)
    return t if alpha is None else t + (alpha,)


def _save(fig: Figure, path: str | Path) -> Path:
    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI, facecolor="white")
    return Path(path)


def _fmt_step(v: float, _pos=None) -> str:
    if abs(v) >= 1000:
        return f"{v / 1000:g}k"
    return f"{v:g}"


def _series_style(names: list[str]) -> dict[str, tuple[tuple[int, int, int], str]]:
    style, extra = {}, iter(_EXTRA_COLORS * 4)
    for i, n in enumerate(names):
        style[n] = (SERIES_COLORS.get(n) or next(extra), SERIES_MARKERS.get(n) or _MARKERS[i % len(_MARKERS)])
    return style


# ============================================================================ learning curves
def learning_curves_png(curves: dict, path: str | Path, title: str | None = None,
                        panel_size: tuple[int, int] = (400, 300)) -> Path:
    """Write the learning curves of a ``qdp-curves`` dict as a PNG (the paper's Fig. 3).

    One panel per skill (in the paper's order, then any others) plus one for whole-task
    success when the points carry it; x = training step, y = success rate in [0, 1]; one line
    with markers per series and a translucent ±1 std band; a point whose mean is ``null``
    (skill never reached) leaves a gap. Panels sit in rows of three; the legend takes the
    last cell (or a strip under the title when the grid is full). ``panel_size`` is the
    (width, height) in pixels of each panel's plotting area. Returns ``path``.
    """
    validate_curves(curves, "curves")
    series: dict[str, list[dict]] = curves["series"]
    names = list(series)
    skills = [s for s in SKILL_ORDER if any(s in p["per_skill"] for pts in series.values() for p in pts)]
    for pts in series.values():
        for p in pts:
            skills += [s for s in p["per_skill"] if s not in skills]
    panels = [(s, s) for s in skills]
    if any("task_success" in p for pts in series.values() for p in pts):
        panels.append(("task", f"{curves.get('furniture') or 'whole'} task success"))
    style = _series_style(names)
    steps = [p["training_step"] for pts in series.values() for p in pts]
    xlo, xhi = min(0.0, min(steps)), max(steps)
    if xhi <= xlo:
        xhi = xlo + 1.0

    ncol = min(3, len(panels) + 1) if len(panels) >= 2 else 2
    legend_cell = len(panels) % ncol != 0
    nrow = math.ceil((len(panels) + (1 if legend_cell else 0)) / ncol)
    pw, ph = panel_size
    ml, mr, mt, mb = 78, 24, 42, 58            # margins of each panel around its plotting area (px)
    top = 78 if legend_cell else 118
    W = ncol * (ml + pw + mr) + 20
    H = top + nrow * (mt + ph + mb) + 16
    fig = Figure(figsize=(W / DPI, H / DPI), dpi=DPI)

    furn = curves.get("furniture") or ""
    title = title or (f"Learning curves{', ' + furn if furn else ''}: per-skill success rate vs training step")
    fig.text(0.5, 1 - 14 / H, title, ha="center", va="top", fontsize=16, color=_c(TEXT))
    sub = curves.get("subtitle") or ("chained per-skill success (given the previous skill succeeded); "
                                     "band: ±1 std over repetitions")
    fig.text(0.5, 1 - 44 / H, sub, ha="center", va="top", fontsize=10.5, color=_c(NOTE))

    def cell(k: int) -> tuple[float, float]:
        r, c = divmod(k, ncol)
        return 10 + c * (ml + pw + mr) + ml, top + r * (mt + ph + mb) + mt   # panel's top-left (px)

    for k, (key, ptitle) in enumerate(panels):
        x0, y0 = cell(k)
        ax = fig.add_axes((x0 / W, 1 - (y0 + ph) / H, pw / W, ph / H))
        ax.set_xlim(xlo, xhi)
        ax.set_ylim(0.0, 1.0)
        ax.set_yticks(np.linspace(0, 1, 6))
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _p: f"{v:.1f}"))
        ax.xaxis.set_major_locator(MaxNLocator(nbins=5, steps=[1, 2, 2.5, 5, 10]))
        ax.xaxis.set_major_formatter(FuncFormatter(_fmt_step))
        ax.grid(True, color=_c(GRID), linewidth=1)
        ax.set_axisbelow(True)
        for sp in ax.spines.values():
            sp.set_color(_c(AXIS))
        ax.tick_params(colors=_c(AXIS), labelcolor=_c(TEXT), labelsize=9.5)
        ax.set_title(ptitle, fontsize=12.5, color=_c(TEXT), pad=10)
        ax.set_xlabel("training step", fontsize=10.5, color=_c(TEXT))
        if k % ncol == 0:
            ax.set_ylabel("success rate", fontsize=10.5, color=_c(TEXT))
        for n in names:
            col, mk = style[n]
            pts = sorted(series[n], key=lambda p: p["training_step"])
            x, m, s = [], [], []
            for p in pts:
                rate = p.get("task_success") if key == "task" else p["per_skill"].get(key)
                mean = rate.get("mean") if rate else None
                x.append(p["training_step"])
                m.append(np.nan if mean is None else mean)       # NaN: a gap in line and band
                s.append(np.nan if mean is None else (rate.get("std") or 0.0))
            x, m, s = np.asarray(x, float), np.asarray(m, float), np.asarray(s, float)
            if np.nansum(s) > 0:
                ax.fill_between(x, np.clip(m - s, 0, 1), np.clip(m + s, 0, 1), color=_c(col, 0.16),
                                linewidth=0, zorder=2)
            ax.plot(x, m, color=_c(col), linewidth=2.2, marker=mk, markersize=7, markeredgecolor="white",
                    markeredgewidth=1.0, zorder=3, clip_on=False)

    handles = [Line2D([], [], color=_c(style[n][0]), marker=style[n][1], linewidth=2.2, markersize=7,
                      markeredgecolor="white") for n in names]
    if legend_cell:
        x0, y0 = cell(len(panels))
        fig.legend(handles, names, loc="upper left", bbox_to_anchor=(x0 / W, 1 - y0 / H), frameon=False,
                   title="method", title_fontsize=12.5, fontsize=11, alignment="left", labelspacing=1.0)
    else:
        fig.legend(handles, names, loc="upper center", bbox_to_anchor=(0.5, 1 - 66 / H), frameon=False,
                   ncol=len(names), fontsize=11)
    return _save(fig, path)


# ============================================================================ Sankey
def sankey_flows(result: dict, max_episodes: int = 100) -> dict:
    """Count the flows of the first ``max_episodes`` episodes through the task's stages.

    Walks each episode's ``outcomes`` in the order of ``result["skills"]``: an episode passes
    a stage when that skill succeeded (or skips it when the skill was never attempted but a
    later one was, as *stabilize* in the order breakdown), and leaves at the first failed skill
    with that outcome's ``cause`` (``null`` → ``"unspecified"``). An episode whose outcomes
    stop after a success without the task succeeding leaves at the next stage as
    ``"timeout"``.

    Returns ``{"episodes": N, "stages": ["start", *skills, "assembled"],
    "entered": {stage: n}, "skipped": {skill: n}, "passed": {skill: n},
    "failed": {skill: {cause: n}}, "assembled": n}`` with ``entered["start"] == N`` and
    ``N == assembled + all failures``; ``entered[skill]`` counts attempts, ``skipped[skill]``
    episodes that went past the stage without attempting it.
    """
    validate_result(result, result.get("_source", "result"))
    episodes = result.get("episodes")
    if not episodes:
        raise ResultsError(f"{result.get('_source', 'result')}: no per-episode outcomes ('episodes' is "
                           f"{'empty' if episodes == [] else 'missing'}); rerun `qdp eval` so the results "
                           f"keep each episode's outcomes")
    if max_episodes < 1:
        raise ValueError(f"max_episodes must be at least 1, got {max_episodes}")
    skills = list(result["skills"])
    eps = episodes[:max_episodes]
    entered = {s: 0 for s in ["start", *skills, "assembled"]}
    skipped = {s: 0 for s in skills}
    passed = {s: 0 for s in skills}
    failed: dict[str, dict[str, int]] = {s: {} for s in skills}
    for e in eps:
        by_skill: dict[str, dict] = {}
        for o in e.get("outcomes") or []:
            s = o.get("skill")
            # keep the first outcome of a skill, unless a later one is its first failure
            if s in passed and (s not in by_skill or (not o.get("success") and by_skill[s].get("success"))):
                by_skill[s] = o
        entered["start"] += 1
        left = False
        for k, s in enumerate(skills):
            o = by_skill.get(s)
            if o is None:
                if e.get("success") or any(t in by_skill for t in skills[k + 1:]):
                    skipped[s] += 1  # never attempted in this setting, yet the episode went on
                    continue
                entered[s] += 1
                failed[s]["timeout"] = failed[s].get("timeout", 0) + 1
                left = True
                break
            entered[s] += 1
            if o.get("success"):
                passed[s] += 1
            else:
                cause = o.get("cause") or "unspecified"
                failed[s][cause] = failed[s].get(cause, 0) + 1
                left = True
                break
        if not left:
            entered["assembled"] += 1
    return {"episodes": len(eps), "stages": ["start", *skills, "assembled"], "entered": entered,
            "skipped": skipped, "passed": passed, "failed": failed, "assembled": entered["assembled"]}


def _cause_order(flows: dict) -> list[str]:
    seen = {c for f in flows["failed"].values() for c in f}
    order = [c for c in CAUSE_COLORS if c in seen]
    return order + sorted(seen - set(order))


def _band(ax, xa: float, ya0: float, ya1: float, xb: float, yb0: float, yb1: float, color, n: int = 40) -> None:
    """A flow band from the vertical segment (xa, ya0..ya1) to (xb, yb0..yb1), smooth-stepped."""
    t = np.linspace(0.0, 1.0, n + 1)
    ease = t * t * (3 - 2 * t)
    ax.fill_between(xa + (xb - xa) * t, ya0 + (yb0 - ya0) * ease, ya1 + (yb1 - ya1) * ease, color=color,
                    linewidth=0, zorder=1)


def sankey_png(result: dict, path: str | Path, max_episodes: int = 100, title: str | None = None) -> Path:
    """Write a Sankey diagram (the paper's Fig. 7) of a ``qdp-eval`` result's episodes.

    Stages left to right: start → each skill → assembled. Node heights and band widths are
    proportional to episode counts (a non-zero flow is at least 2 px wide so it stays
    visible); at each skill the failures branch down to one box per cause, coloured by cause,
    each labelled with its count. Uses the first ``max_episodes`` episodes (see
    :func:`sankey_flows`). The image is :data:`W_SANKEY` pixels wide. Returns ``path``.
    """
    fl = sankey_flows(result, max_episodes)
    N = fl["episodes"]
    causes = _cause_order(fl)
    stages = fl["stages"]
    x_left, x_right, node_w = 90, W_SANKEY - 170, 22
    xs = [x_left + (x_right - x_left) * i / (len(stages) - 1) for i in range(len(stages))]
    y_top, main_h, gap = 120, 300, 30
    scale = main_h / max(N, 1)

    def hgt(n):
        return 0.0 if n == 0 else max(2.0, n * scale)

    fail_y0 = y_top + main_h + 60          # failure boxes start here
    stack = max([sum(hgt(n) + gap for n in fl["failed"][s].values() if n) - gap for s in stages[1:-1]] + [0])
    W, H = W_SANKEY, int(max(640, fail_y0 + stack + 100))
    fig = Figure(figsize=(W / DPI, H / DPI), dpi=DPI)
    ax = fig.add_axes((0, 0, 1, 1))        # data coordinates are pixels, y down
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)
    ax.axis("off")
    renderer = FigureCanvasAgg(fig).get_renderer()

    label = result.get("label") or result.get("name")
    what = f"{result['furniture']}" + (f", randomness {result['randomness']}" if result.get("randomness") else "")
    title = title or f"{label} on {what}: success and failure flows over {N} roll-outs"
    t = ax.text(W / 2, 14, title, ha="center", va="top", fontsize=16, color=_c(TEXT))
    for size in (14.5, 13, 11.5, 10):  # a long row label shrinks the title rather than running off the image
        if t.get_window_extent(renderer).width <= W - 20:
            break
        t.set_fontsize(size)
    ax.text(W / 2, 46, "band widths proportional to roll-outs; failures branch off at the skill that failed, "
                       "split by cause", ha="center", va="top", fontsize=9.5, color=_c(NOTE))

    for i, st in enumerate(stages):
        x = xs[i]
        if st == "start":
            n_in, n_out, note = N, N, f"{N} roll-outs"
        elif st == "assembled":
            n_in, n_out, note = fl["assembled"], 0, f"{fl['assembled']} ({fl['assembled'] / N:.0%})"
        else:
            att, skp = fl["entered"][st], fl["skipped"][st]
            n_in, n_out = att + skp, fl["passed"][st] + skp
            note = f"{fl['passed'][st]}/{att} passed" if att else "not attempted"
            if att and skp:
                note += f", {skp} skipped"
        # the node: attempted roll-outs dark (green at the end), skipped ones light grey below
        h_in, h_att = hgt(n_in), hgt(n_in - fl["skipped"].get(st, 0))
        if h_in > 0:
            ax.add_patch(Rectangle((x, y_top), node_w, max(h_in, 2), color=_c(SKIP_COLOR), linewidth=0, zorder=3))
        if h_att > 0:
            col = DONE_COLOR if st == "assembled" else NODE_COLOR
            ax.add_patch(Rectangle((x, y_top), node_w, max(h_att, 2), color=_c(col), linewidth=0, zorder=3))
        ax.text(x + node_w / 2, y_top - 17, st, ha="center", va="bottom", fontsize=12, color=_c(TEXT))
        ax.text(x + node_w / 2, y_top - 1, note, ha="center", va="bottom", fontsize=9.5, color=_c(NODE_COLOR))
        if st == "assembled":
            break
        if n_out > 0:
            h = hgt(n_out)
            _band(ax, x + node_w, y_top, y_top + h, xs[i + 1], y_top, y_top + h, _c(FLOW_COLOR, 120 / 255))
            mx = (x + node_w + xs[i + 1]) / 2
            inside = h >= 24
            ax.text(mx, y_top + h / 2 if inside else y_top + h + 4, str(n_out), ha="center",
                    va="center" if inside else "top", fontsize=11, color=_c(TEXT), zorder=4)
        if st == "start":
            continue
        # failures of this skill, stacked under the passing part of the node
        fails = [(c, fl["failed"][st].get(c, 0)) for c in causes if fl["failed"][st].get(c, 0) > 0]
        ya = y_top + hgt(n_out)
        bx = (x + node_w + xs[i + 1]) / 2 - 10
        by = fail_y0
        for c, n in fails:
            h = hgt(n)
            col = CAUSE_COLORS.get(c, (120, 120, 120))
            _band(ax, x + node_w, ya, ya + h, bx, by, by + h, _c(col, 150 / 255))
            ax.add_patch(Rectangle((bx, by), 14, max(h, 2), color=_c(col), linewidth=0, zorder=3))
            ax.text(bx + 20, by + max(h, 2) / 2, f"{n} {CAUSE_LABELS.get(c, c)}", ha="left", va="center",
                    fontsize=9.5, color=_c(TEXT))
            ya += h
            by += h + gap

    # legend: the two kinds of flow, then the failure causes present
    items = [(FLOW_COLOR, "continuing"), (DONE_COLOR, f"assembled: {fl['assembled']}/{N} ({fl['assembled'] / N:.0%})")]
    if any(fl["skipped"].values()):
        items.append((SKIP_COLOR, "skill not attempted (passed through)"))
    items += [(CAUSE_COLORS.get(c, (120, 120, 120)), "failed: " + CAUSE_LABELS.get(c, c)) for c in causes]
    fig.legend([Patch(color=_c(col)) for col, _ in items], [lab for _, lab in items], loc="lower left",
               bbox_to_anchor=(x_left / W, 22 / H), ncol=len(items), frameon=False, fontsize=10.5,
               handlelength=1.2, handleheight=1.2, columnspacing=2.2, borderaxespad=0)
    return _save(fig, path)


def sankey_html(result: dict, path: str | Path, max_episodes: int = 100, png_name: str | None = None,
                title: str | None = None) -> Path:
    """Write an HTML page with the Sankey PNG (written beside it, as ``png_name`` or the page's
    name with ``.png``) and a table of the flows. Returns the page's path."""
    path = Path(path)
    png = path.with_suffix(".png") if png_name is None else path.with_name(png_name)
    sankey_png(result, png, max_episodes, title=title)
    fl = sankey_flows(result, max_episodes)
    causes = _cause_order(fl)
    head = "".join(f"<th>{html.escape(CAUSE_LABELS.get(c, c))}</th>" for c in causes)
    rows = []
    for s in fl["stages"][1:-1]:
        n = fl["entered"][s]
        rate = f"{fl['passed'][s] / n:.2f}" if n else "—"
        cells = "".join(f"<td>{fl['failed'][s].get(c, 0)}</td>" for c in causes)
        rows.append(f"<tr><td>{html.escape(s)}</td><td>{n}</td><td>{fl['passed'][s]}</td><td>{rate}</td>{cells}</tr>")
    label = html.escape(str(result.get("label") or result.get("name")))
    page = (
        "<!doctype html><meta charset=utf-8>"
        f"<title>{label} — flows</title><style>body{{font-family:sans-serif;margin:24px}}"
        "table{border-collapse:collapse}td,th{border:1px solid #bbb;padding:4px 10px;text-align:right}"
        "td:first-child{text-align:left}img{max-width:100%}</style>"
        f"<h2>{label} on {html.escape(result['furniture'])}: {fl['episodes']} roll-outs</h2>"
        f"<img src='{html.escape(png.name)}' alt='Sankey diagram'>"
        f"<table><tr><th>stage</th><th>entered</th><th>passed</th><th>chained rate</th>{head}</tr>"
        + "".join(rows)
        + f"<tr><td>assembled</td><td colspan={3 + len(causes)}>{fl['assembled']} / {fl['episodes']}</td></tr>"
        "</table>"
    )
    return write_text_atomic(path, page)
