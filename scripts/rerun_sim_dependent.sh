#!/usr/bin/env bash
# Re-run every figure that stands on the simulator after a physics change (issue 17):
# the expert's quality on the four tables, the simulator's speed (this tree and, for the
# ratio, the tree before the change: BEFORE_SRC=<path to that tree's src>), the shipped
# models' Table 1 rows at 5 x 50 under stable names, and the hierarchy row. Each step is
# resumable or cheap to repeat: re-running the script skips finished evaluations.
#   bash scripts/rerun_sim_dependent.sh [expert|speed|rows|hierarchy ...]   (default: all)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
QDP="$PY -m qdp.cli.main"
CK=checkpoints/qdp_cpu_square_table
steps=${*:-expert speed rows hierarchy}

for s in $steps; do case $s in
expert)
  $PY benchmarks/expert_quality.py --furniture one_leg --randomness med --episodes 100 --seed 0 --workers 2 \
      --out results/expert_quality_one_leg_med.json
  for r in low med high; do
    $PY benchmarks/expert_quality.py --furniture square_table --randomness $r --episodes 100 --seed 0 --workers 2 \
        --out results/expert_quality_square_table_$r.json
  done ;;
speed)
  $PY benchmarks/sim_speed.py --out results/sim_speed.json
  if [ -n "${BEFORE_SRC:-}" ]; then  # the same benchmark on the tree before the change, right after
    (cd "$BEFORE_SRC/.." && PYTHONPATH="$BEFORE_SRC" "$OLDPWD/$PY" benchmarks/sim_speed.py \
        --out "$OLDPWD/results/sim_speed_before_issue17.json")
  fi ;;
rows)
  $QDP eval --policy qdp --policy-dir $CK --furniture one_leg --randomness med --rollouts 50 --repetitions 5 \
      --envs 10 --workers 2 --row none --name qdp-shipped \
      --label "QDP (shipped models, encoder's estimates)" --out results/eval/sq5/qdp-shipped.json --quiet
  $QDP eval --policy qdp --policy-dir $CK --pose-refine icp --furniture one_leg --randomness med --rollouts 50 \
      --repetitions 5 --envs 10 --workers 2 --row none --name qdp-shipped-icp \
      --label "QDP (shipped models) + mesh-fitting refinement (ours)" --out results/eval/sq5/qdp-shipped-icp.json --quiet ;;
hierarchy)
  $QDP eval-hierarchy --furniture square_table --randomness med --low-level qdp --checkpoints $CK --pose-refine icp \
      --episodes 50 --seed 20000 --workers 2 --out results/hierarchy/qdp_icp_square_table_med.json --quiet ;;
*) echo "unknown step $s (expert, speed, rows, hierarchy)" >&2; exit 2 ;;
esac; done
