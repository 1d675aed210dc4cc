#!/bin/bash
# Issue 17: the paper's simulation table from the 10 x 10 rows of scripts/results15_closed_loop.sh: rows DP3,
# DP3 w/ colour, RDT-style, ACT, DP and CogRobot (goal-act with goals from the flow route), columns transfer-cube
# and two-arm-lift, with each row's difference to DP paired by seed. A row not run yet is left out (its cells
# '-'). Usage: scripts/results17_table.sh [OUT] (default runs/results15/closed-loop/issue17-table.md).
# The rows: `scripts/results15_policy.sh dp3|dp3-color|rdt-small TASK 0` then
# `scripts/results15_closed_loop.sh TASK 10 10 dp3 dp3-color rdt`; ACT, DP and CogRobot as in docs/results.md.
cd "$(dirname "$0")/.."
out=${1:-runs/results15/closed-loop/issue17-table.md}
evals=(); labels=()
# a row's eval.json under runs/, else its committed copy docs/evals/TASK-10x10/ROW.json (runs/ does not outlive a
# checkout; scripts/results15_closed_loop.sh makes the copy)
add() {
  local e=$1/eval.json; [ -f "$e" ] || e=docs/evals/$(basename "$(dirname "$1")")/$(basename "$1").json
  [ -f "$e" ] && { evals+=("$e"); labels+=(--label "$2"); }; return 0
}
for t in transfer-cube two-arm-lift; do
  O=runs/results15/closed-loop/$t-10x10
  # transfer-cube's ACT: the stronger of its two, continued as long as goal-act trained (6500 steps; 89/100 against
  # 75/100 at 4500), so the baseline is not the weaker one; two-arm-lift's has one (4500 steps)
  act=act; [ $t = transfer-cube ] && act=act-ft
  add $O/dp3 "DP3 (point cloud)"; add $O/dp3-color "DP3 (point cloud w/ colour)"; add $O/rdt "RDT-style (multi-view)"
  add $O/$act "ACT"; add $O/dp "DP"; add $O/gact-flow "CogRobot (goal-act, flow route)"
done
[ ${#evals[@]} -gt 0 ] || { echo "$0: no 10 x 10 rows yet under runs/results15/closed-loop"; exit 2; }
base=(); printf '%s\n' "${labels[@]}" | grep -qxF DP && base=(--baseline DP)  # paired to DP where its row is here
.venv/bin/cogrobot eval-table "${evals[@]}" "${labels[@]}" "${base[@]}" --out "$out"
