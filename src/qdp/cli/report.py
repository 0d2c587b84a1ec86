"""``qdp report``: the evaluation's results JSON turned into what a person looks at.

- ``qdp report table RESULTS... [--out table.md] [--readme README.md --marker eval-table]``
- ``qdp report curves CURVES.json --out curves.png``
- ``qdp report sankey RESULT.json --out sankey.png [--episodes 100] [--html]``

Wired in by ``qdp.cli.main`` through :func:`register`.
"""

from __future__ import annotations

import argparse
import shlex


def _cmd_table(args: argparse.Namespace) -> int:
    from qdp.evaluation.reports import (
        load_results,
        paper_table,
        splice_readme,
        write_table,
    )

    rows = load_results(args.results)
    command = "qdp report table " + " ".join(shlex.quote(p) for p in args.results)
    text = paper_table(rows, paper=not args.no_paper, command=command)
    print(text, end="")
    if args.out:
        print(f"wrote {write_table(rows, args.out, paper=not args.no_paper, command=command)}")
    if args.readme:
        print(f"spliced into {splice_readme(args.readme, args.marker, text)} between "
              f"<!-- {args.marker}:start --> and <!-- {args.marker}:end -->")
    return 0


def _cmd_curves(args: argparse.Namespace) -> int:
    from qdp.evaluation.plots import learning_curves_png
    from qdp.evaluation.reports import load_curves

    print(f"wrote {learning_curves_png(load_curves(args.curves), args.out, title=args.title)}")
    return 0


def _cmd_sankey(args: argparse.Namespace) -> int:
    from pathlib import Path

    from qdp.evaluation.plots import sankey_flows, sankey_html, sankey_png
    from qdp.evaluation.reports import load_results

    (result,) = load_results([args.result])
    if args.html:  # the page and the PNG beside it
        page = Path(args.out).with_suffix(".html")
        sankey_html(result, page, max_episodes=args.episodes, png_name=Path(args.out).name, title=args.title)
        print(f"wrote {args.out}\nwrote {page}")
    else:
        print(f"wrote {sankey_png(result, args.out, max_episodes=args.episodes, title=args.title)}")
    fl = sankey_flows(result, args.episodes)
    for s in fl["stages"][1:-1]:
        fails = ", ".join(f"{c} {n}" for c, n in fl["failed"][s].items()) or "none"
        print(f"  {s:<10} entered {fl['entered'][s]:>4}  passed {fl['passed'][s]:>4}  failed: {fails}")
    print(f"  assembled  {fl['assembled']}/{fl['episodes']}")
    return 0


def _cmd_hierarchy(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from qdp.agent.evaluate import markdown_table

    rows = []
    for f in args.results:
        try:
            rows.append(json.loads(Path(f).read_text()))
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"cannot read hierarchy results {f}: {e}") from None
    md = markdown_table(rows)
    md += f"\nMade by `qdp report hierarchy {' '.join(args.results)}`.\n"
    print(md)
    if args.out:
        Path(args.out).write_text(md)
    return 0


def register(subparsers) -> None:
    """Add ``qdp report {table,curves,sankey}`` to an argparse sub-parsers object."""
    rp = subparsers.add_parser("report", help="tables and figures of the evaluation from its results JSON")
    sub = rp.add_subparsers(dest="report", required=True)

    t = sub.add_parser("table", help="the paper's Table 1 (Markdown) from qdp eval results files")
    t.add_argument("results", nargs="+", help="results JSON files of qdp eval, one per row (any order)")
    t.add_argument("--out", default=None, help="also write the Markdown to this file")
    t.add_argument("--readme", default=None, help="splice the table into this file between the markers")
    t.add_argument("--marker", default="eval-table",
                   help="marker name: the table goes between <!-- NAME:start --> and <!-- NAME:end -->")
    t.add_argument("--no-paper", action="store_true", help="leave out the paper's own numbers")
    t.set_defaults(func=_cmd_table)

    c = sub.add_parser("curves", help="learning curves PNG (per-skill success vs training step)")
    c.add_argument("curves", help="a qdp-curves JSON file")
    c.add_argument("--out", required=True, help="PNG to write")
    c.add_argument("--title", default=None)
    c.set_defaults(func=_cmd_curves)

    h = sub.add_parser("hierarchy", help="table (Markdown) of qdp eval-hierarchy results files")
    h.add_argument("results", nargs="+")
    h.add_argument("--out", default=None, help="also write the Markdown to this file")
    h.set_defaults(func=_cmd_hierarchy)

    s = sub.add_parser("sankey", help="Sankey PNG of success/failure flows through the skills")
    s.add_argument("result", help="one qdp eval results JSON file (with its episodes)")
    s.add_argument("--out", required=True, help="PNG to write")
    s.add_argument("--episodes", type=int, default=100, help="use the first N episodes (default 100, as the paper)")
    s.add_argument("--html", action="store_true", help="also write an HTML page (PNG + table of the flows)")
    s.add_argument("--title", default=None)
    s.set_defaults(func=_cmd_sankey)
