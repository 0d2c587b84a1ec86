"""The paper's whole low-level evaluation in one command: train what is missing, evaluate every row
of Table 1, the learning curves (Fig. 3) and the failure Sankey diagram (Fig. 7), then write the
table, the PNGs and the README section.

    python benchmarks/paper_eval.py --quick      # 1 x 20 roll-outs per row, 10 per curve point
    python benchmarks/paper_eval.py              # the paper's 5 x 50 roll-outs per row

Every step is resumable (training runs continue from their checkpoints, evaluations from their
recorded episodes), so re-running the command after an interruption finishes the job. Training
runs one model at a time on one core; evaluations use ``--workers`` processes.

Rows: BC, DP3, QDP, QDP w/o query (encoder trained without the query structure, QDP's decoders),
QDP w/o rot-inv (encoder and decoders with quaternions), QDP-A (decoders on true states), and QDP
v/ shape, v/ order, v/ tabletop.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from qdp.rollout.runner import SKILL_NAMES

QDP = ".venv/bin/qdp" if Path(".venv/bin/qdp").exists() else "qdp"


def sh(cmd: list[str], log: list) -> None:
    t0 = time.perf_counter()
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)
    log.append({"command": " ".join(cmd), "wall_time_s": round(time.perf_counter() - t0, 1)})


def trained(run: Path) -> bool:
    return (run / "model" / "meta.json").is_file()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", default="data/one_leg_med.zarr")
    ap.add_argument("--runs", default="runs", help="where the policy folders live")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--run-prefix", default=None,
                    help="policy folders <runs>/<prefix>, <prefix>_quat, <prefix>_noquery (default qdp_<preset>)")
    ap.add_argument("--quick", action="store_true", help="1 x 20 roll-outs per row, 10 per learning-curve point")
    ap.add_argument("--rollouts", type=int, default=None)
    ap.add_argument("--repetitions", type=int, default=None)
    ap.add_argument("--curve-rollouts", type=int, default=None)
    ap.add_argument("--rows", default="bc,dp3,qdp,qdp-noquery,qdp-quat,qdp-a,qdp-shape,qdp-order,qdp-tabletop")
    ap.add_argument("--onpolicy-encoder", default=None, metavar="DIR",
                    help="add the row 'qdp-onpolicy': QDP's decoders with the encoder in DIR/encoder, fine-tuned "
                         "on on-policy states (qdp collect-states; train encoder --extra-store)")
    ap.add_argument("--no-curves", action="store_true")
    ap.add_argument("--no-report", action="store_true",
                    help="skip the table, the README section and the figures (a partial re-run: make them with qdp report)")
    ap.add_argument("--curve-methods", default="qdp,qdp-a,dp3,bc",
                    help="the learning curves to (re)make; the other series of an existing curves.json are kept")
    ap.add_argument("--baseline-store", default=None,
                    help="BC and DP3's demonstrations (default --store). The paper trains them on a fixed leg; "
                         "the one_leg store (leg 4 every time) is that, the square_table store is not")
    ap.add_argument("--baseline-run", default=None,
                    help="BC and DP3's folder under --runs (default: the QDP folder, <runs>/<prefix>)")
    ap.add_argument("--termination", default=None, choices=["learned", "privileged"],
                    help="BC and DP3's termination (qdp eval --termination; default learned)")
    ap.add_argument("--cloud", default="synthetic", choices=["synthetic", "rendered"],
                    help="the learned rows' cloud (qdp eval --cloud; QDP-A reads true states either way): "
                         "synthetic, the paper's protocol (default), or rendered, the deployable path")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--envs", type=int, default=10)
    ap.add_argument("--results", default="results/eval")
    ap.add_argument("--readme", default="README.md")
    ap.add_argument("--tag", default=None,
                    help="results sub-folder and README marker eval-table-<tag> (default quick / full, "
                         "-rendered appended for --cloud rendered)")
    a = ap.parse_args()
    R = a.rollouts or (20 if a.quick else 50)
    S = a.repetitions or (1 if a.quick else 5)
    CR = a.curve_rollouts or (10 if a.quick else 50)
    tag = a.tag or (("quick" if a.quick else "full") + ("" if a.cloud == "synthetic" else f"-{a.cloud}"))
    runs = Path(a.runs)
    prefix = a.run_prefix or f"qdp_{a.preset}"
    main_dir, quat_dir, nq_dir = runs / prefix, runs / f"{prefix}_quat", runs / f"{prefix}_noquery"
    base_dir = runs / a.baseline_run if a.baseline_run else main_dir
    res_dir = Path(a.results) / tag
    log: list = []
    rows = a.rows.split(",")
    if a.onpolicy_encoder and "qdp-onpolicy" not in rows:
        rows.insert(rows.index("qdp") + 1 if "qdp" in rows else len(rows), "qdp-onpolicy")
    if "qdp-onpolicy" in rows and not a.onpolicy_encoder:
        ap.error("the row qdp-onpolicy needs --onpolicy-encoder")
    t0 = time.perf_counter()

    # ---------------------------------------------------------------- training
    common = ["--store", a.store, "--preset", a.preset, "--quiet"]
    curve_methods = set() if a.no_curves else set(a.curve_methods.split(","))
    need_qdp = any(r.startswith("qdp") for r in rows) or bool(curve_methods & {"qdp", "qdp-a"})
    if need_qdp and not trained(main_dir / "encoder"):
        sh([QDP, "train", "encoder", "--out", str(main_dir), *common], log)
    for s in SKILL_NAMES:
        if need_qdp and not trained(main_dir / f"decoder_{s}"):
            sh([QDP, "train", "decoder", "--skill", s, "--out", str(main_dir), *common], log)
    base_common = ["--store", a.baseline_store or a.store, "--preset", a.preset, "--quiet"]
    for b in ("bc", "dp3"):
        if (b in rows or b in curve_methods) and not trained(base_dir / b):
            sh([QDP, "train", b, "--out", str(base_dir), *base_common], log)
    if "qdp-noquery" in rows and not trained(nq_dir / "encoder"):
        sh([QDP, "train", "encoder", "--no-query", "--out", str(nq_dir), *common], log)
    if "qdp-quat" in rows:
        if not trained(quat_dir / "encoder"):
            sh([QDP, "train", "encoder", "--rotation", "quat", "--out", str(quat_dir), *common], log)
        for s in SKILL_NAMES:
            if not trained(quat_dir / f"decoder_{s}"):
                sh([QDP, "train", "decoder", "--skill", s, "--rotation", "quat", "--out", str(quat_dir), *common], log)

    # -------------------------------------------------------------- evaluation
    term = ["--termination", a.termination] if a.termination else []
    spec = {
        "bc": ["--policy", "bc", "--policy-dir", str(base_dir), *term],
        "dp3": ["--policy", "dp3", "--policy-dir", str(base_dir), *term],
        "qdp": ["--policy", "qdp", "--policy-dir", str(main_dir)],
        "qdp-noquery": ["--policy", "qdp", "--policy-dir", str(main_dir), "--encoder-dir", str(nq_dir),
                        "--name", "qdp-noquery", "--label", "QDP w/o query",
                        "--row", "qdp_wo_query"],
        "qdp-quat": ["--policy", "qdp", "--policy-dir", str(quat_dir), "--name", "qdp-quat",
                     "--label", "QDP w/o rot-inv", "--row", "qdp_wo_rotinv"],
        "qdp-a": ["--policy", "qdp-a", "--policy-dir", str(main_dir)],
        "qdp-onpolicy": ["--policy", "qdp", "--policy-dir", str(main_dir), "--encoder-dir", str(a.onpolicy_encoder),
                         "--name", "qdp-onpolicy", "--label", "QDP + on-policy encoder (ours)"],
        "qdp-shape": ["--policy", "qdp", "--policy-dir", str(main_dir), "--breakdown", "shape"],
        "qdp-order": ["--policy", "qdp", "--policy-dir", str(main_dir), "--breakdown", "order"],
        "qdp-tabletop": ["--policy", "qdp", "--policy-dir", str(main_dir), "--breakdown", "tabletop"],
    }
    outs = []
    for row in rows:
        out = res_dir / f"{row}.json"
        cloud = [] if row == "qdp-a" else ["--cloud", a.cloud]
        sh([QDP, "eval", *spec[row], *cloud, "--rollouts", str(R), "--repetitions", str(S), "--envs", str(a.envs),
            "--workers", str(a.workers), "--out", str(out), "--quiet"], log)
        outs.append(out)

    # ---------------------------------------------------------- learning curves
    curves_path = res_dir / "curves.json"
    if not a.no_curves:
        series: dict = json.loads(curves_path.read_text())["series"] if curves_path.exists() else {}
        wanted = curve_methods

        def steps_of(run: Path) -> list[int]:
            return sorted(int(p.name[5:]) for p in (run / "checkpoints").glob("step_*") if p.is_dir())

        # checkpoints every decoder has (insert and screw train longer than stabilize and grasp)
        if wanted & {"qdp", "qdp-a"}:
            dec_steps = sorted(set.intersection(*(set(steps_of(main_dir / f"decoder_{s}"))
                                                  for s in SKILL_NAMES)))
            enc_steps = steps_of(main_dir / "encoder")
            enc_total = max(enc_steps)
        for name, pol in (("QDP", "qdp"), ("QDP-A", "qdp-a"), ("DP3", "dp3"), ("BC", "bc")):
            if pol not in wanted:
                continue
            pts = []
            run_dir = main_dir if pol.startswith("qdp") else base_dir
            run_steps = dec_steps if pol.startswith("qdp") else steps_of(base_dir / pol)
            total = max(run_steps)
            for st in run_steps:
                frac = st / total
                cmd = [QDP, "eval", "--policy", pol, "--policy-dir", str(run_dir), "--checkpoint-step", str(st),
                       "--rollouts", str(CR), "--repetitions", "1", "--envs", str(a.envs), "--workers", str(a.workers),
                       "--seed", "30000", "--name", f"{pol}-step{st}", "--quiet"]
                if pol in ("bc", "dp3"):
                    cmd += term
                if pol == "qdp":  # pair with the encoder checkpoint nearest the same training fraction
                    est = min(enc_steps, key=lambda e: abs(e / enc_total - frac))
                    cmd += ["--encoder-step", str(est)]
                out = res_dir / "curves" / f"{pol}-step{st}.json"
                sh(cmd + ["--out", str(out)], log)
                r = json.loads(out.read_text())
                pts.append({"training_step": st, "training_fraction": round(frac, 3), "per_skill": r["per_skill"],
                            "task_success": r["task_success"]})
            series[name] = pts
        from qdp.common.files import write_json_atomic

        write_json_atomic(curves_path, {"schema": "qdp-curves", "schema_version": 1, "furniture": "one_leg",
                                        "rollouts_per_point": CR, "series": series})

    # ---------------------------------------------------------------- reports
    if not a.no_report:
        sh([QDP, "report", "table", *map(str, outs), "--out", str(res_dir / "table.md"), "--readme", a.readme,
            "--marker", f"eval-table-{tag}"], log)
        if not a.no_curves:
            sh([QDP, "report", "curves", str(curves_path), "--out", str(res_dir / "learning_curves.png")], log)
        if "qdp" in rows:
            sh([QDP, "report", "sankey", str(res_dir / "qdp.json"), "--out", str(res_dir / "sankey_qdp.png")], log)
    from qdp.common.files import write_json_atomic

    log_name = "run_log.json" if not a.no_report else f"run_log_{'_'.join(rows)}.json"
    write_json_atomic(res_dir / log_name, {"command": "python benchmarks/paper_eval.py " + " ".join(sys.argv[1:]),
                                                 "rollouts": R, "repetitions": S, "curve_rollouts": CR,
                                                 "wall_time_s": round(time.perf_counter() - t0, 1), "steps": log})
    return 0


if __name__ == "__main__":
    sys.exit(main())
