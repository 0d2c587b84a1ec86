"""Figures of the paper's evaluation drawn with PIL alone (no matplotlib): the learning curves
of its Fig. 3 and the Sankey diagram of its Fig. 7.

- :func:`learning_curves_png`: per-skill success rate (and whole-task success) against
  training step, one panel each, one line per method with a ±1 std band, shared legend.
- :func:`sankey_flows` / :func:`sankey_png` / :func:`sankey_html`: success and failure flows
  of up to 100 roll-outs through the stages start → skills → assembled, failures branching off
  at the stage where they happen, split by cause (pose estimation, manipulation, simulation
  unstable, time-out).

Inputs are the ``qdp-curves`` and ``qdp-eval`` dicts of :mod:`qdp.evaluation.reports`.
"""

from __future__ import annotations

import html
import math
from pathlib import Path

from qdp.common.files import atomic_path
from qdp.evaluation.reports import SKILL_ORDER, ResultsError, _write_atomic, validate_curves, validate_result

# Okabe-Ito-like palette, safe for colour-blind readers; series keep fixed colours by name.
SERIES_COLORS = {
    "QDP": (0, 114, 178), "QDP-A": (230, 159, 0), "DP3": (0, 158, 115), "BC": (204, 121, 167),
}
_EXTRA_COLORS = [(213, 94, 0), (86, 180, 233), (120, 120, 120), (240, 228, 66), (0, 0, 0)]
SERIES_MARKERS = {"QDP": "circle", "QDP-A": "square", "DP3": "triangle", "BC": "diamond"}
_MARKERS = ("circle", "square", "triangle", "diamond", "down")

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
GRID = (228, 228, 228)
AXIS = (60, 60, 60)
TEXT = (25, 25, 25)


def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def _text_size(draw, text: str, font) -> tuple[int, int]:
    x0, y0, x1, y1 = draw.textbbox((0, 0), text, font=font)
    return x1 - x0, y1 - y0


def _text(draw, xy, text, font, fill=TEXT, anchor="la"):
    draw.text(xy, text, fill=fill, font=font, anchor=anchor)


def _save(img, path: str | Path) -> Path:
    with atomic_path(path) as tmp:
        img.save(tmp, format="PNG", optimize=True)
    return Path(path)


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """Round tick values (1, 2, 2.5, 5 × 10^k steps) covering [lo, hi]."""
    if hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(n, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    t0 = math.floor(lo / step) * step
    ticks = []
    t = t0
    while t <= hi + 1e-9 * step:
        ticks.append(round(t, 10))
        t += step
    return ticks


def _fmt_step(v: float) -> str:
    if abs(v) >= 1000:
        return f"{v / 1000:g}k"
    return f"{v:g}"


def _marker(draw, kind: str, x: float, y: float, r: float, fill) -> None:
    if kind == "circle":
        draw.ellipse([x - r, y - r, x + r, y + r], fill=fill, outline="white")
    elif kind == "square":
        draw.rectangle([x - r * 0.85, y - r * 0.85, x + r * 0.85, y + r * 0.85], fill=fill, outline="white")
    elif kind == "triangle":
        draw.polygon([(x, y - r * 1.1), (x - r, y + r * 0.75), (x + r, y + r * 0.75)], fill=fill, outline="white")
    elif kind == "down":
        draw.polygon([(x, y + r * 1.1), (x - r, y - r * 0.75), (x + r, y - r * 0.75)], fill=fill, outline="white")
    else:  # diamond
        draw.polygon([(x, y - r * 1.15), (x + r, y), (x, y + r * 1.15), (x - r, y)], fill=fill, outline="white")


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
    from PIL import Image, ImageDraw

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
    xt = _nice_ticks(min(0.0, min(steps)), max(steps), 5)
    xlo, xhi = xt[0], max(xt[-1], max(steps))

    ncol = min(3, len(panels) + 1) if len(panels) >= 2 else 2
    legend_cell = len(panels) % ncol != 0
    nrow = math.ceil((len(panels) + (1 if legend_cell else 0)) / ncol)
    pw, ph = panel_size
    ml, mr, mt, mb = 78, 24, 42, 58            # margins of each panel around its plotting area
    top = 78 if legend_cell else 118
    W = ncol * (ml + pw + mr) + 20
    H = top + nrow * (mt + ph + mb) + 16
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    f_title, f_panel, f_tick, f_label, f_leg = _font(22), _font(17), _font(13), _font(14), _font(15)

    furn = curves.get("furniture") or ""
    # (PIL's default font has no em dash or arrows: keep titles to ASCII, '±' and '·')
    title = title or (f"Learning curves{', ' + furn if furn else ''}: per-skill success rate vs training step")
    _text(d, (W / 2, 16), title, f_title, anchor="ma")
    sub = curves.get("subtitle") or ("chained per-skill success (given the previous skill succeeded); "
                                     "band: ±1 std over repetitions")
    _text(d, (W / 2, 46), sub, f_label, fill=(90, 90, 90), anchor="ma")

    def legend(x0: float, y0: float, vertical: bool) -> None:
        x, y = x0, y0
        for n in names:
            col, mk = style[n]
            d.line([x, y + 9, x + 34, y + 9], fill=col, width=3)
            _marker(d, mk, x + 17, y + 9, 5.5, col)
            _text(d, (x + 44, y + 9), n, f_leg, anchor="lm")
            if vertical:
                y += 30
            else:
                x += 44 + _text_size(d, n, f_leg)[0] + 36

    for k, (key, ptitle) in enumerate(panels):
        r, c = divmod(k, ncol)
        x0 = 10 + c * (ml + pw + mr) + ml
        y0 = top + r * (mt + ph + mb) + mt
        x1, y1 = x0 + pw, y0 + ph

        def X(v, x0=x0):
            return x0 + (v - xlo) / (xhi - xlo) * pw

        def Y(v, y1=y1):
            return y1 - v * ph

        _text(d, ((x0 + x1) / 2, y0 - 30), ptitle, f_panel, anchor="ma")
        for t in [i / 5 for i in range(6)]:
            d.line([x0, Y(t), x1, Y(t)], fill=GRID, width=1)
            d.line([x0 - 5, Y(t), x0, Y(t)], fill=AXIS, width=1)
            _text(d, (x0 - 9, Y(t)), f"{t:.1f}", f_tick, anchor="rm")
        for t in xt:
            if xlo - 1e-9 <= t <= xhi + 1e-9:
                d.line([X(t), y0, X(t), y1], fill=GRID, width=1)
                d.line([X(t), y1, X(t), y1 + 5], fill=AXIS, width=1)
                _text(d, (X(t), y1 + 9), _fmt_step(t), f_tick, anchor="ma")
        _text(d, ((x0 + x1) / 2, y1 + 30), "training step", f_label, anchor="ma")
        if c == 0:
            lab = "success rate"
            tw, th = _text_size(d, lab, f_label)
            tile = Image.new("RGB", (tw + 4, th + 8), "white")
            _text(ImageDraw.Draw(tile), (2, 2), lab, f_label)
            tile = tile.rotate(90, expand=True)
            img.paste(tile, (int(x0 - 66), int((y0 + y1) / 2 - tile.height / 2)))

        # bands on a translucent layer, then lines and markers
        band = Image.new("RGBA", img.size, (0, 0, 0, 0))
        bd = ImageDraw.Draw(band)
        lines = []
        for n in names:
            col, mk = style[n]
            pts = sorted(series[n], key=lambda p: p["training_step"])
            seg, segs = [], []
            for p in pts:
                rate = p.get("task_success") if key == "task" else p["per_skill"].get(key)
                m = rate.get("mean") if rate else None
                if m is None:
                    if seg:
                        segs.append(seg)
                    seg = []
                    continue
                s = rate.get("std") or 0.0
                seg.append((p["training_step"], m, s))
            if seg:
                segs.append(seg)
            for seg in segs:
                if len(seg) >= 2 and any(s > 0 for _, _, s in seg):
                    upper = [(X(t), Y(min(1.0, m + s))) for t, m, s in seg]
                    lower = [(X(t), Y(max(0.0, m - s))) for t, m, s in reversed(seg)]
                    bd.polygon(upper + lower, fill=col + (40,))
                lines.append((col, mk, [(X(t), Y(m)) for t, m, _ in seg]))
        img.paste(Image.alpha_composite(img.convert("RGBA"), band).convert("RGB"))
        d = ImageDraw.Draw(img)
        for col, mk, xy in lines:
            if len(xy) >= 2:
                d.line(xy, fill=col, width=3, joint="curve")
        for col, mk, xy in lines:
            for x, y in xy:
                _marker(d, mk, x, y, 5.5, col)
        d.rectangle([x0, y0, x1, y1], outline=AXIS, width=1)

    if legend_cell:
        k = len(panels)
        r, c = divmod(k, ncol)
        x0 = 10 + c * (ml + pw + mr) + ml
        y0 = top + r * (mt + ph + mb) + mt
        _text(d, (x0 + 10, y0 + 10), "method", f_panel)
        legend(x0 + 14, y0 + 44, vertical=True)
    else:
        total = sum(44 + _text_size(d, n, f_leg)[0] + 36 for n in names) - 36
        legend(W / 2 - total / 2, 74, vertical=False)
    return _save(img, path)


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


def _band(draw, xa: float, ya0: float, ya1: float, xb: float, yb0: float, yb1: float, fill, n: int = 40) -> None:
    """A flow band from the vertical segment (xa, ya0..ya1) to (xb, yb0..yb1), smooth-stepped."""
    def ease(t):
        return t * t * (3 - 2 * t)

    top = [(xa + (xb - xa) * t, ya0 + (yb0 - ya0) * ease(t)) for t in (i / n for i in range(n + 1))]
    bot = [(xa + (xb - xa) * t, ya1 + (yb1 - ya1) * ease(t)) for t in (i / n for i in range(n, -1, -1))]
    draw.polygon(top + bot, fill=fill)


def sankey_png(result: dict, path: str | Path, max_episodes: int = 100, title: str | None = None) -> Path:
    """Write a Sankey diagram (the paper's Fig. 7) of a ``qdp-eval`` result's episodes.

    Stages left to right: start → each skill → assembled. Node heights and band widths are
    proportional to episode counts (a non-zero flow is at least 2 px wide so it stays
    visible); at each skill the failures branch down to one box per cause, coloured by cause,
    each labelled with its count. Uses the first ``max_episodes`` episodes (see
    :func:`sankey_flows`). Returns ``path``.
    """
    from PIL import Image, ImageDraw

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
    img = Image.new("RGB", (W, H), "white")
    f_title, f_node, f_cnt, f_small, f_leg = _font(22), _font(16), _font(15), _font(13), _font(14)
    d = ImageDraw.Draw(img)

    label = result.get("label") or result.get("name")
    what = f"{result['furniture']}" + (f", randomness {result['randomness']}" if result.get("randomness") else "")
    title = title or f"{label} on {what}: success and failure flows over {N} roll-outs"
    font = f_title
    for size in (20, 18, 16, 14):  # a long row label shrinks the title rather than running off the image
        if _text_size(d, title, font)[0] <= W - 20:
            break
        font = _font(size)
    _text(d, (W / 2, 16), title, font, anchor="ma")
    _text(d, (W / 2, 46), "band widths proportional to roll-outs; failures branch off at the skill that failed, "
                          "split by cause", f_small, fill=(90, 90, 90), anchor="ma")

    layer = Image.new("RGBA", img.size, (0, 0, 0, 0))
    ld = ImageDraw.Draw(layer)
    node_boxes = []
    fail_boxes = []
    flow_labels = []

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
        n_skip = fl["skipped"].get(st, 0)
        node_boxes.append((x, y_top, x + node_w, y_top + hgt(n_in), st, note, hgt(n_in - n_skip)))
        if st == "assembled":
            break
        if n_out > 0:
            h = hgt(n_out)
            _band(ld, x + node_w, y_top, y_top + h, xs[i + 1], y_top, y_top + h, FLOW_COLOR + (120,))
            flow_labels.append(((x + node_w + xs[i + 1]) / 2, y_top + h / 2, n_out, h))
        if st == "start":
            continue
        # failures of this skill, stacked under the passing part of the node
        fails = [(c, fl["failed"][st].get(c, 0)) for c in causes if fl["failed"][st].get(c, 0) > 0]
        ya = y_top + hgt(n_out)
        bx = (x + node_w + xs[i + 1]) / 2 - 10
        by = fail_y0
        for c, n in fails:
            h = hgt(n)
            _band(ld, x + node_w, ya, ya + h, bx, by, by + h, CAUSE_COLORS.get(c, (120, 120, 120)) + (150,))
            fail_boxes.append((bx, by, bx + 14, by + h, c, n))
            ya += h
            by += h + gap
    img.paste(Image.alpha_composite(img.convert("RGBA"), layer).convert("RGB"))
    d = ImageDraw.Draw(img)

    for x, y, n, h in flow_labels:
        s = str(n)
        th = _text_size(d, s, f_cnt)[1]
        if h >= th + 6:
            _text(d, (x, y), s, f_cnt, anchor="mm")
        else:
            _text(d, (x, y - h / 2 - 4), s, f_cnt, anchor="md")
    for x0, y0, x1, y1, st, note, h_att in node_boxes:
        col = (DONE_COLOR if st == "assembled" else (70, 70, 70))
        if y1 > y0:  # skipped roll-outs (skill not attempted) in light grey below the attempted ones
            d.rectangle([x0, y0, x1, max(y1, y0 + 2)], fill=SKIP_COLOR)
        if h_att > 0:
            d.rectangle([x0, y0, x1, max(y0 + h_att, y0 + 2)], fill=col)
        _text(d, ((x0 + x1) / 2, y0 - 34), st, f_node, anchor="ma")
        _text(d, ((x0 + x1) / 2, y0 - 14), note, f_small, fill=(70, 70, 70), anchor="ma")
    for x0, y0, x1, y1, c, n in fail_boxes:
        col = CAUSE_COLORS.get(c, (120, 120, 120))
        d.rectangle([x0, y0, x1, max(y1, y0 + 2)], fill=col)
        _text(d, (x1 + 6, (y0 + max(y1, y0 + 2)) / 2), f"{n} {CAUSE_LABELS.get(c, c)}", f_small, anchor="lm")

    # legend: the two kinds of flow, then the failure causes present
    ly, lx = H - 46, x_left
    items = [(FLOW_COLOR, "continuing"), (DONE_COLOR, f"assembled: {fl['assembled']}/{N} ({fl['assembled'] / N:.0%})")]
    if any(fl["skipped"].values()):
        items.append((SKIP_COLOR, "skill not attempted (passed through)"))
    items += [(CAUSE_COLORS.get(c, (120, 120, 120)), "failed: " + CAUSE_LABELS.get(c, c)) for c in causes]
    for col, lab in items:
        d.rectangle([lx, ly, lx + 16, ly + 16], fill=col)
        _text(d, (lx + 22, ly + 8), lab, f_leg, anchor="lm")
        lx += 22 + _text_size(d, lab, f_leg)[0] + 30
    return _save(img, path)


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

    return _write_atomic(path, page)
