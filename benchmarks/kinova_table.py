"""The Panda-trained low level across arms: the Kinova rows beside the Panda's, on the same seeds.

    python benchmarks/kinova_table.py --panda results/eval/sq5/qdp-shipped-icp.json \\
        --rows results/kinova/qdp-zeroshot-icp.json results/kinova/qdp-zeroshot-gripper-icp.json \\
        --out results/kinova/table.json

Each row's per-skill success (the paper's chained rate: successes over attempts of that skill),
the median error of the queried part's estimate over each skill's steps (the held leg's in
insert and screw), task success with its 95 % Wilson interval, and the ratio of its task success to the Panda's,
all on the seeds and repetitions every row ran (the Panda's 5 x 50 log holds the Kinova rows'
repetitions among its own). Writes the JSON and a Markdown table beside it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from qdp.agent.deploy import wilson_interval
from qdp.common.files import write_json_atomic, write_text_atomic

SKILLS = ("stabilize", "grasp", "insert", "screw")


def _episodes(path: str) -> tuple[dict, dict]:
    d = json.loads(Path(path).read_text())
    return d, {(e["seed"], e["repetition"]): e for e in d["episodes"]}


def row(label: str, eps: list[dict], extra: dict) -> dict:
    per = {}
    for s in SKILLS:
        tries = [o for e in eps for o in e["outcomes"] if o["skill"] == s]
        ok = sum(bool(o["success"]) for o in tries)
        err = [o["est_error_mm"]["part_pos"] for o in tries
               if (o.get("est_error_mm") or {}).get("part_pos") is not None]
        per[s] = {"attempts": len(tries), "successes": ok, "rate": round(ok / len(tries), 4) if tries else None,
                  # the queried part's estimate (the encoder's, refined) against the truth, over the skill
                  "part_error_mm_median": round(float(np.median(err)), 3) if err else None}
    n_ok = sum(bool(e["success"]) for e in eps)
    lo, hi = wilson_interval(n_ok, len(eps))
    causes: dict[str, dict[str, int]] = {}
    for e in eps:
        for o in e["outcomes"]:
            if not o["success"] and o.get("cause"):
                c = causes.setdefault(o["skill"], {})
                c[o["cause"]] = c.get(o["cause"], 0) + 1
    return {"label": label, **extra, "episodes": len(eps), "per_skill": per,
            "task_success": round(n_ok / len(eps), 4), "task_wilson_95": [round(lo, 4), round(hi, 4)],
            "failure_causes": causes}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--panda", required=True, help="the Panda's qdp eval results JSON (the same policy)")
    ap.add_argument("--rows", nargs="+", required=True, help="qdp eval results JSONs of the Kinova rows")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    panda_d, panda = _episodes(args.panda)
    rows = [_episodes(p) for p in args.rows]
    keys = set(panda)
    for _, eps in rows:
        keys &= set(eps)
    keys = sorted(keys)
    if not keys:
        raise SystemExit("the rows share no (seed, repetition) with the Panda's log")
    base = row(panda_d["label"] + " -- Panda", [panda[k] for k in keys],
               {"robot": "panda", "file": args.panda})
    out_rows = [base]
    for path, (d, eps) in zip(args.rows, rows):
        cfg = d.get("config", {})
        r = row(d["label"], [eps[k] for k in keys],
                {"robot": cfg.get("robot"), "cloud_gripper": cfg.get("cloud_gripper") or cfg.get("robot"), "file": path})
        r["task_ratio_to_panda"] = round(r["task_success"] / base["task_success"], 3) if base["task_success"] else None
        out_rows.append(r)
    result = {"benchmark": "kinova_table",
              "command": "python benchmarks/kinova_table.py --panda " + args.panda + " --rows " + " ".join(args.rows)
                         + " --out " + args.out,
              "seeds": sorted({s for s, _ in keys}), "repetitions": sorted({r for _, r in keys}), "rows": out_rows}
    write_json_atomic(args.out, result)
    lines = ["| row | robot | gripper in the clouds | " + " | ".join(SKILLS) + " | task (95 % CI) | task / Panda |",
             "|---|---|---|" + "---|" * len(SKILLS) + "---|---|"]
    for r in out_rows:
        cells = [f"{r['per_skill'][s]['rate']:.2f}" if r["per_skill"][s]["rate"] is not None else "—" for s in SKILLS]
        lo, hi = r["task_wilson_95"]
        ratio = r.get("task_ratio_to_panda")
        lines.append(f"| {r['label']} | {r['robot']} | {r.get('cloud_gripper', r['robot'])} | " + " | ".join(cells)
                     + f" | {r['task_success']:.2f} ({lo:.2f}–{hi:.2f}) | {'—' if ratio is None else f'{ratio:.2f}'} |")
    write_text_atomic(Path(args.out).with_suffix(".md"), "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
