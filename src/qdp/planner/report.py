"""What a person looks at after the high-level evaluation: the Fig.-6-style PNG of a benchmark's
results and ``qdp plan``'s page of one episode (each step's annotated image, prompt and answer)."""

from __future__ import annotations

import html
import json
from pathlib import Path

from qdp.planner.benchmark import EpisodeRecord, query_json, query_name
from qdp.planner.loop import VlmPlanner


def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


COLORS = {"success": (76, 153, 76), "incorrect_skill": (214, 69, 65), "incorrect_object": (242, 153, 74),
          "invalid": (148, 103, 189), "other": (160, 160, 160)}


def plot_results(results: dict, path: str | Path) -> Path:
    """A PNG in the style of the paper's Fig. 6: (a) outcome shares per variant and scenario
    (success, incorrect skill query, incorrect object query, answer rejected, skill failed),
    (b) success rate
    against history length n."""
    from PIL import Image, ImageDraw

    res = results["results"]
    scen = results["scenarios"]
    main = [v for v in ("qdp", "w/o VLM-PC", "w/o marks", "w/o history") if v in res]
    hist = [v for v in (f"n={n}" for n in range(6)) if v in res]
    W, H = 1400, 560
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    f, fs, fb = _font(16), _font(13), _font(19)
    d.text((20, 10), f"High-level planner evaluation -- backend: {results['backend']}; "
                     f"{results['episodes_per_scenario']} episodes per scenario", fill="black", font=fb)

    def axes(x0, y0, x1, y1, title, ylabel):
        d.rectangle([x0, y0, x1, y1], outline="black")
        for t in range(0, 11, 2):
            y = y1 - (y1 - y0) * t / 10
            d.line([x0 - 5, y, x0, y], fill="black")
            d.line([x0, y, x1, y], fill=(225, 225, 225))
            d.text((x0 - 40, y - 8), f"{t / 10:.1f}", fill="black", font=fs)
        d.text((x0, y0 - 28), title, fill="black", font=f)
        tw = int(d.textlength(ylabel, font=fs)) + 4
        lab = Image.new("RGB", (tw, 20), "white")
        ImageDraw.Draw(lab).text((2, 2), ylabel, fill="black", font=fs)
        lab = lab.rotate(90, expand=True)
        img.paste(lab, (int(x0 - 70), int((y0 + y1) / 2 - tw / 2)))

    # (a) stacked bars
    x0, y0, x1, y1 = 90, 80, 820, 460
    axes(x0, y0, x1, y1, "(a) outcome of each variant (share of episodes)", "fraction")
    groups = [(v, s) for v in main for s in scen]
    bw = (x1 - x0) / max(len(groups), 1)
    for k, (v, s) in enumerate(groups):
        r = res[v][s]["rates"]
        parts = [("success", r["success"]), ("incorrect_skill", r["incorrect_skill"]),
                 ("incorrect_object", r["incorrect_object"]), ("invalid", r["invalid_answer"]),
                 ("other", r["skill_failed"] + r["query_limit"])]
        bx0 = x0 + k * bw + bw * 0.15 + (bw * 0.1 if k % len(scen) == 0 else -bw * 0.05)
        bx1 = bx0 + bw * 0.7
        y = y1
        for name, frac in parts:
            h = (y1 - y0) * frac
            if h > 0:
                d.rectangle([bx0, y - h, bx1, y], fill=COLORS[name], outline="black")
            y -= h
        d.text((bx0, y1 + 6), s, fill="black", font=fs)
        if k % len(scen) == 0:
            d.text((bx0, y1 + 24), v, fill="black", font=f)
    ly = y1 + 52
    lx = x0
    for name, label in [("success", "success"), ("incorrect_skill", "incorrect skill query"),
                        ("incorrect_object", "incorrect object query"), ("invalid", "answer rejected"),
                        ("other", "skill failed (low level)")]:
        d.rectangle([lx, ly, lx + 16, ly + 16], fill=COLORS[name], outline="black")
        d.text((lx + 22, ly), label, fill="black", font=fs)
        lx += 160

    # (b) success vs n
    x0, y0, x1, y1 = 920, 80, 1360, 460
    axes(x0, y0, x1, y1, "(b) success rate vs history length n", "success")
    if hist:
        xs = {v: x0 + 30 + (x1 - x0 - 60) * k / max(len(hist) - 1, 1) for k, v in enumerate(hist)}
        for v, x in xs.items():
            d.text((x - 12, y1 + 6), v, fill="black", font=fs)
        for si, s in enumerate(scen):
            col = [(31, 119, 180), (214, 39, 40), (44, 160, 44)][si % 3]
            pts = [(xs[v], y1 - (y1 - y0) * res[v][s]["success_rate"]) for v in hist]
            d.line(pts, fill=col, width=3)
            for p in pts:
                d.ellipse([p[0] - 5, p[1] - 5, p[0] + 5, p[1] + 5], fill=col)
            d.line([x0 + 10, y1 + 40 + 20 * si, x0 + 40, y1 + 40 + 20 * si], fill=col, width=3)
            d.text((x0 + 48, y1 + 32 + 20 * si), s, fill="black", font=fs)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)
    return path


def write_episode_report(planner: VlmPlanner, record: EpisodeRecord, out: str | Path, columns: int = 4) -> dict:
    """``qdp plan``'s output: ``index.html`` (each step's annotated image, prompt, answer and
    query), ``strip.png`` (the annotated images with the chosen query under each) and
    ``episode.json``. Returns the paths."""
    from io import BytesIO

    from PIL import Image, ImageDraw

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cards, tiles = [], []
    for k, st in enumerate(planner.steps):
        name = f"step_{k:02d}_{st.kind}.png"
        (out / name).write_bytes(st.image)
        ans = json.dumps(st.parsed, indent=1) if st.parsed is not None else st.answer
        q = "" if st.kind == "identify" else f"query: {query_name(planner.spec, st.query)}"
        rej = "".join(f"<p class=rej>rejected: {html.escape(e)}</p>" for e in st.errors)
        cards.append(f"<div class=card><h3>step {st.step} &middot; {st.kind}</h3><img src='{name}'>"
                     f"<p><b>{html.escape(q)}</b></p>{rej}<details><summary>prompt</summary><pre>{html.escape(st.prompt)}</pre>"
                     f"</details><pre>{html.escape(ans or '')}</pre></div>")
        im = Image.open(BytesIO(st.image)).convert("RGB")
        cap = Image.new("RGB", (im.width, 40), "white")
        dd = ImageDraw.Draw(cap)
        label = "identify components" if st.kind == "identify" else (
            "plan once" if st.kind == "plan_once" else (q or ""))
        if st.kind == "replan" and st.parsed and st.parsed.get("perturbation"):
            label += "  (!)"
        dd.text((4, 2), f"step {st.step}: {label}", fill="black", font=_font(13))
        if st.kind == "replan" and st.parsed:
            dd.text((4, 20), st.parsed.get("reasoning", "")[:48], fill=(90, 90, 90), font=_font(11))
        tile = Image.new("RGB", (im.width, im.height + 40), "white")
        tile.paste(im, (0, 0))
        tile.paste(cap, (0, im.height))
        tiles.append(tile)
    summary = f"<p>seed {record.seed}, scenario {record.scenario}, variant {html.escape(record.variant)}: " \
              f"<b>{record.outcome}</b>" + (f"; perturbation: {html.escape(record.perturbation)}" if record.perturbation else "") + \
              (f"; failure: {html.escape(json.dumps(record.failure))}" if record.failure else "") + "</p>"
    page = ("<!doctype html><meta charset=utf-8><title>qdp plan</title><style>body{font-family:sans-serif}"
            ".card{display:inline-block;vertical-align:top;width:340px;margin:6px;padding:6px;border:1px solid #ccc}"
            ".card img{width:320px}pre{white-space:pre-wrap;font-size:11px}.rej{color:#b00}</style>"
            f"<h2>qdp plan &mdash; backend {html.escape(planner.client.name)}</h2>{summary}" + "".join(cards))
    (out / "index.html").write_text(page)
    paths = {"html": str(out / "index.html")}
    if tiles:
        tw, th = tiles[0].width, tiles[0].height
        rows = (len(tiles) + columns - 1) // columns
        strip = Image.new("RGB", (tw * min(columns, len(tiles)), th * rows), "white")
        for k, t in enumerate(tiles):
            strip.paste(t, ((k % columns) * tw, (k // columns) * th))
        strip.save(out / "strip.png")
        paths["png"] = str(out / "strip.png")
    (out / "episode.json").write_text(json.dumps({**record.as_dict(), "backend": planner.client.name,
                                                  "steps": [{"step": s.step, "kind": s.kind, "answer": s.answer,
                                                             "rejected": s.rejected, "errors": s.errors,
                                                             "query": query_json(s.query)} for s in planner.steps]}, indent=1))
    paths["json"] = str(out / "episode.json")
    return paths
