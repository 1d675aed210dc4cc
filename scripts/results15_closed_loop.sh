#!/bin/bash
# Issue 15 item 4: the paper's closed-loop protocol on one task, rows DP, CogRobot (goal-diffusion with
# goals from the flow route), SFT goals (the flow ablation) and oracle goals; then the table with Wilson
# intervals and each row's difference to DP paired by seed (the same simulator seeds for every row).
# Usage: scripts/results15_closed_loop.sh TASK [SEEDS] [RUNS] [ROWS...]
#   TASK: two-arm-lift | transfer-cube | lift-bag | pull-box (the Realman scene, issue 18); ROWS (default dp flow sft oracle; also act: ACT, ...-act-sSEED;
#   dp3, dp3-color: DP3 on point clouds, xyz or with colour (issue 17), ...-dp3-sSEED, ...-dp3-color-sSEED; rdt:
#   rdt-small on several views, ...-rdt-small-sSEED; flow-planner: goal-diffusion
#   trained on planner goals, ...-s0-planner, with goals from the flow route; flow-realft: its control, the
#   real-goal run continued as long on real goals, ...-s0-realft; sft-planner: the policy trained on the SFT
#   twin's goals, ...-s0-sftgoals, with goals from the SFT twin; flow-goal8: the flow route with
#   predicted frame 8 of 16 as the goal, 16 steps ahead, instead of the last; flow-replan8: replanning every 8
#   steps instead of 16; flow-augment: the real-goal run continued on real goals with goal augmentation,
#   ...-s0-augment, the control flow-realft's recipe plus policy.goal_augment; flow-planner-flow: the planner-goal
#   fine-tune that also sees the predicted flow (policy.goal_flow channels), ...-s0-planner-flow;
#   flow-planner-replan8: the planner-goal policy replanning every 8 steps; act-ft: ACT continued (...-act-sSEED-ft,
#   the control of goal-act); gact-flow-px: gact-flow with the compositing threshold chosen on training clips
#   (session 19, scripts/static_px_sweep.py: transfer-cube 0.5 px, two-arm-lift 0.25; cogrobot eval --static-px);
#   gact-oracle, gact-flow, gact-sft: goal-act (ACT with a goal image, fine-tuned from
#   ACT: ...-goal-act-sSEED-ft) with oracle goals, goals from the flow route, goals from the SFT twin; gact-exact:
#   goal-act with goals from the exact-flow route, text-to-flow and flow-to-video trained on the simulator's exact
#   flow, runs/results15/exact-t2f/TASK; gact-curves: goal-act with goals from the flow route trained until its
#   held-out scores stopped improving, runs/results15/curves/TASK, results_remaining.sh issue15-curves). BASELINE: the table's paired
#   baseline row label (default DP; the table has no paired differences while its row has not run)
# Policies: runs/results15/policy/TASK-{diffusion-policy,goal-diffusion}-sSEED (SEED default 0); planners: the video
# ablation's runs/results15/video/TASK/conditioner-{concat,none}/seed0. One torch thread, niced;
# a row whose eval.json exists is skipped (delete it to rerun). Each row's eval.json is copied to
# docs/evals/TASK-SEEDSxRUNS[-sSEED]/ROW.json, to commit: runs/ does not outlive a checkout, and eval-table reads
# the copy as well (scripts/results17_table.sh).
cd "$(dirname "$0")/.."
export MUJOCO_GL=egl HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
t=$1; seeds=${2:-10}; runs=${3:-10}; shift; shift; shift
rows=${*:-dp flow sft oracle}
case $t in
  two-arm-lift) sim="--sim robosuite --task two-arm-lift --max-steps 250" ;;
  transfer-cube) sim="--sim aloha --task transfer-cube --max-steps 400" ;;
  lift-bag) sim="--sim realman --task lift-bag --max-steps 300" ;;   # issue 18; the expert takes 180 steps
  pull-box) sim="--sim realman --task pull-box --max-steps 500" ;;   # the expert takes 360
  *) echo "unknown task $t (two-arm-lift | transfer-cube | lift-bag | pull-box)"; exit 2 ;;
esac
P=runs/results15/policy; V=runs/results15/video/$t; O=runs/results15/closed-loop/$t-${seeds}x$runs
s=s${SEED:-0}; [ "$s" = s0 ] || O=$O-$s  # SEED: the policies' training seed (default 0; rows of another go to ...-sSEED)
mkdir -p $O runs/logs
for row in $rows; do
  case $row in
    dp) args="--policy $P/$t-diffusion-policy-$s" ;;
    act) args="--policy $P/$t-act-$s" ;;
    dp3) args="--policy $P/$t-dp3-$s" ;;
    dp3-color) args="--policy $P/$t-dp3-color-$s" ;;
    rdt) args="--policy $P/$t-rdt-small-$s" ;;
    act-ft) args="--policy $P/$t-act-$s-ft" ;;
    gact-oracle) args="--policy $P/$t-goal-act-$s-ft --planner oracle --replan-every 16" ;;
    gact-flow) args="--policy $P/$t-goal-act-$s-ft --planner $V/conditioner-concat/seed0 --replan-every 16" ;;
    gact-exact) args="--policy $P/$t-goal-act-$s-ft --planner runs/results15/exact-t2f/$t --replan-every 16" ;;
    gact-curves) args="--policy $P/$t-goal-act-$s-ft --planner runs/results15/curves/$t --replan-every 16" ;;
    gact-sft) args="--policy $P/$t-goal-act-$s-ft --planner $V/conditioner-none/seed0 --replan-every 16" ;;
    gact-flow-px) case $t in transfer-cube) px=0.5 ;; two-arm-lift) px=0.25 ;; *) echo "gact-flow-px: no chosen threshold for $t"; exit 2 ;; esac
      args="--policy $P/$t-goal-act-$s-ft --planner $V/conditioner-concat/seed0 --replan-every 16 --static-px $px" ;;
    flow) args="--policy $P/$t-goal-diffusion-$s --planner $V/conditioner-concat/seed0 --replan-every 16" ;;
    sft) args="--policy $P/$t-goal-diffusion-$s --planner $V/conditioner-none/seed0 --replan-every 16" ;;
    oracle) args="--policy $P/$t-goal-diffusion-$s --planner oracle --replan-every 16" ;;
    flow-planner) args="--policy $P/$t-goal-diffusion-$s-planner --planner $V/conditioner-concat/seed0 --replan-every 16" ;;
    flow-realft) args="--policy $P/$t-goal-diffusion-$s-realft --planner $V/conditioner-concat/seed0 --replan-every 16" ;;
    sft-planner) args="--policy $P/$t-goal-diffusion-$s-sftgoals --planner $V/conditioner-none/seed0 --replan-every 16" ;;
    flow-goal8) args="--policy $P/$t-goal-diffusion-$s --planner $V/conditioner-concat/seed0 --replan-every 16 --goal-frame 8" ;;
    flow-replan8) args="--policy $P/$t-goal-diffusion-$s --planner $V/conditioner-concat/seed0 --replan-every 8" ;;
    flow-augment) args="--policy $P/$t-goal-diffusion-$s-augment --planner $V/conditioner-concat/seed0 --replan-every 16" ;;
    flow-planner-flow) args="--policy $P/$t-goal-diffusion-$s-planner-flow --planner $V/conditioner-concat/seed0 --replan-every 16" ;;
    flow-planner-replan8) args="--policy $P/$t-goal-diffusion-$s-planner --planner $V/conditioner-concat/seed0 --replan-every 8" ;;
    *) echo "unknown row $row (dp dp3 dp3-color rdt act act-ft gact-oracle gact-flow gact-flow-px gact-exact gact-curves gact-sft flow sft oracle flow-planner flow-realft sft-planner flow-goal8 flow-replan8 flow-augment flow-planner-flow flow-planner-replan8)"; exit 2 ;;
  esac
  if [ -f $O/$row/eval.json ]; then echo "$O/$row: done"; else
    /usr/bin/time -v nice -n 10 .venv/bin/cogrobot --threads 1 eval $sim $args --seeds $seeds --runs $runs \
      --out $O/$row >> runs/logs/closed-loop-$(basename $O)-$row.log 2>&1 || exit 1
  fi
  mkdir -p docs/evals/$(basename $O) && cp $O/$row/eval.json docs/evals/$(basename $O)/$row.json
done
labels=(); evals=()
for row in dp dp3 dp3-color rdt act act-ft gact-flow gact-flow-px gact-exact gact-curves gact-sft gact-oracle flow flow-planner flow-planner-flow flow-planner-replan8 flow-realft flow-augment flow-goal8 flow-replan8 sft sft-planner oracle; do
  [ -f $O/$row/eval.json ] || continue
  case $row in dp) l=DP;; dp3) l="DP3 (point cloud)";; dp3-color) l="DP3 (point cloud w/ colour)";; rdt) l="RDT-style (multi-view)";; act) l="ACT (temporal ensembling)";; act-ft) l="ACT, continued as long as goal-act";; gact-flow) l="CogRobot with goal-act (flow route)";; gact-flow-px) l="CogRobot, compositing threshold chosen on training clips";; gact-exact) l="goal-act, exact-flow route";; gact-curves) l="CogRobot, planner trained to its held-out best";; gact-sft) l="goal-act, SFT goals";; gact-oracle) l="goal-act, oracle goals";; flow) l="CogRobot (flow route)";; flow-planner) l="CogRobot, policy trained on planner goals";; flow-realft) l="CogRobot, policy trained as long on real goals";; sft-planner) l="SFT goals, policy trained on SFT goals";; flow-goal8) l="CogRobot, goal = predicted frame 8";; flow-replan8) l="CogRobot, replan every 8";; flow-augment) l="CogRobot, policy trained as long on augmented real goals";; flow-planner-flow) l="CogRobot, planner-goal policy that sees the predicted flow";; flow-planner-replan8) l="CogRobot, planner-goal policy, replan every 8";; sft) l="SFT goals";; oracle) l="oracle goals";; esac
  labels+=(--label "$l"); evals+=($O/$row)
done
# the paired table against BASELINE where its row has run (a checkout may hold only some rows), else rates alone
base=(); printf '%s\n' "${labels[@]}" | grep -qxF -- "${BASELINE:-DP}" && base=(--baseline "${BASELINE:-DP}")
.venv/bin/cogrobot eval-table "${evals[@]}" "${labels[@]}" "${base[@]}" --out $O/table.md
