"""Behaviour lock for refactors: a small fixed set of evaluations whose episode records must not move.

``python scripts/golden.py check`` re-runs the set into a temporary folder and compares every
episode record with the committed ones in ``tests/data/golden/`` (exit 1 and a diff on any
difference); ``python scripts/golden.py record`` rewrites them (do this only in a commit that is
*meant* to change behaviour — physics, the expert, the shipped models — and say so in its message).

The set: ``qdp eval`` of the scripted expert (3 one_leg episodes) and of the shipped QDP with the
mesh-fitting refinement (2 episodes), and one ``qdp eval-hierarchy`` one_leg episode over the
shipped low level. Wall times and other run-dependent fields are dropped before comparing.
About two minutes on two cores.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "data" / "golden"
CK = "checkpoints/qdp_cpu_square_table"
RUNS = {
    "expert": ["eval", "--policy", "expert", "--furniture", "one_leg", "--rollouts", "3", "--repetitions", "1",
               "--envs", "3", "--workers", "1"],
    "qdp_icp": ["eval", "--policy", "qdp", "--policy-dir", CK, "--pose-refine", "icp", "--furniture", "one_leg",
                "--rollouts", "2", "--repetitions", "1", "--envs", "2", "--workers", "1"],
    "hierarchy": ["eval-hierarchy", "--furniture", "one_leg", "--low-level", "qdp", "--checkpoints", CK,
                  "--episodes", "1", "--workers", "1"],
}
VOLATILE = {"wall_time_s", "wall_s", "time_s", "elapsed_s", "git_commit", "created", "timestamp"}


def _strip(x):
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in VOLATILE}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def _records(folder: Path) -> list[dict]:
    """Every episode record of a run's episode log, sorted by seed (worker files merged)."""
    recs = []
    for part in sorted(folder.glob("*.jsonl")):
        recs += [json.loads(line) for line in part.read_text().splitlines() if line.strip()]
    return sorted((_strip(r) for r in recs), key=lambda r: (r.get("repetition", 0), r["seed"]))


def run(out: Path) -> dict[str, list[dict]]:
    got = {}
    for name, argv in RUNS.items():
        res = out / f"{name}.json"
        subprocess.run([sys.executable, "-m", "qdp.cli.main", *argv, "--out", str(res), "--quiet"], cwd=ROOT,
                       check=True, stdout=subprocess.DEVNULL)
        logs = [p for p in out.iterdir() if p.is_dir() and p.name.startswith(name + ".")]
        if len(logs) != 1:
            raise SystemExit(f"golden: expected one episode log beside {res}, found {[p.name for p in logs]}")
        got[name] = _records(logs[0])
    return got


def main(argv: list[str]) -> int:
    mode = argv[0] if argv else "check"
    if mode not in ("check", "record"):
        print("usage: python scripts/golden.py [check|record]", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        got = run(Path(tmp))
    if mode == "record":
        GOLDEN.mkdir(parents=True, exist_ok=True)
        for name, recs in got.items():
            (GOLDEN / f"{name}.json").write_text(json.dumps(recs, indent=1, sort_keys=True) + "\n")
        print(f"golden: recorded {sum(map(len, got.values()))} episodes in {GOLDEN}")
        return 0
    bad = 0
    for name, recs in got.items():
        want = json.loads((GOLDEN / f"{name}.json").read_text())
        if recs != want:
            bad += 1
            print(f"golden: {name} differs")
            for a, b in zip(want, recs):
                if a != b:
                    print("  committed:", json.dumps(a, sort_keys=True)[:600])
                    print("  now:      ", json.dumps(b, sort_keys=True)[:600])
                    break
            if len(want) != len(recs):
                print(f"  {len(want)} committed episodes, {len(recs)} now")
    if bad:
        return 1
    print(f"golden: all {sum(map(len, got.values()))} episodes identical")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
