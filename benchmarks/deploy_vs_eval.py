"""Does a simulated deployment assemble as often as the evaluation on the same path and seeds?

Compares ``qdp deploy --arm sim --rig sim`` (the hierarchy through the arm and rig contracts, the
safety filter, the log; :mod:`qdp.agent.deploy`) with a ``qdp eval --cloud rendered`` results file
(the low level alone, queries in the oracle's order), on the seeds they share: whole-task success of each with its 95 % Wilson
interval, whether each lies in the other's interval, each skill's first attempt per seed that
reached it (the low level's share, apart from the planner's), and the per-seed outcomes.

    python benchmarks/deploy_vs_eval.py --deploy results/deploy/sim_one_leg_seeds20000-20019.json \\
        --eval results/eval/rendered/qdp-shipped-icp.json --out results/deploy/deploy_vs_eval_one_leg.json
"""

from __future__ import annotations

import argparse
import json
import sys

from qdp.agent.deploy import wilson_interval


def _first(runs: dict, seeds: list, skill: str, deploy: bool = False) -> dict:
    """The first attempt at ``skill`` per seed that reached it: ``{"reached", "successes", "rate"}``
    (the deploy's from its judged query names, ``"<skill> ... (failed)"``; the eval's from its outcomes)."""
    reached = ok = 0
    for s in seeds:
        if deploy:
            first = next((q for q in runs[s]["queries"] if q.split(" ", 1)[0] == skill), None)
            if first is None:
                continue
            reached += 1
            ok += not first.endswith("(failed)")
        else:
            first = next((o for o in runs[s]["outcomes"] if o["skill"] == skill), None)
            if first is None:
                continue
            reached += 1
            ok += bool(first["success"])
    return {"reached": reached, "successes": ok, "rate": round(ok / reached, 4) if reached else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--deploy", required=True, help="qdp deploy --arm sim summary JSON (--out)")
    ap.add_argument("--eval", required=True, help="qdp eval results JSON on the same cloud path")
    ap.add_argument("--repetition", type=int, default=0, help="the eval's repetition whose seeds are compared")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    dep = json.load(open(args.deploy))
    ev = json.load(open(args.eval))
    d = {e["seed"]: e for e in dep["per_episode"]}
    e = {x["seed"]: x for x in ev["episodes"] if x.get("repetition", 0) == args.repetition}
    seeds = sorted(set(d) & set(e))
    if not seeds:
        raise SystemExit("the two files share no seed")
    kd = sum(bool(d[s]["task_success"]) for s in seeds)
    ke = sum(bool(e[s]["success"]) for s in seeds)
    n = len(seeds)
    ci_d, ci_e = wilson_interval(kd, n), wilson_interval(ke, n)
    out = {"seeds": seeds, "n": n,
           "deploy": {"file": args.deploy, "cloud": "rendered", "task_success": round(kd / n, 4), "ci95": ci_d,
                      "outcomes": {o: sum(d[s]["outcome"] == o for s in seeds) for o in {d[s]["outcome"] for s in seeds}}},
           "eval": {"file": args.eval, "cloud": ev.get("cloud"), "pose_refine": ev.get("config", {}).get("pose_refine"),
                    "task_success": round(ke / n, 4), "ci95": ci_e},
           "deploy_in_eval_ci": ci_e[0] <= kd / n <= ci_e[1], "eval_in_deploy_ci": ci_d[0] <= ke / n <= ci_d[1],
           "both_succeed": sum(bool(d[s]["task_success"]) and bool(e[s]["success"]) for s in seeds),
           "per_seed": [{"seed": s, "deploy": d[s]["outcome"] + (" ok" if d[s]["task_success"] else ""),
                         "deploy_queries": d[s]["queries"], "eval": "ok" if e[s]["success"] else "failed"} for s in seeds]}
    out["per_skill_first_attempt"] = {sk: {"deploy": _first(d, seeds, sk, deploy=True), "eval": _first(e, seeds, sk)}
                                      for sk in ("stabilize", "grasp", "insert", "screw")}
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print(json.dumps({k: out[k] for k in ("n", "deploy", "eval", "deploy_in_eval_ci", "eval_in_deploy_ci", "both_succeed",
                                          "per_skill_first_attempt")},
                     indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
