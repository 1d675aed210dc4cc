#!/bin/bash
# Issue 15: a policy on data/demos/TASK (100 demos with geometry) trained until the held-out open-loop
# action error stops improving (val_fraction 0.1, every 500 steps, patience 6), resumable.
# Usage: [GOALS=CACHE] scripts/results15_policy.sh POLICY [TASK] [SEED]
#   POLICY: diffusion-policy | goal-diffusion | act | goal-act (ACT, and ACT with a goal image: no diffusion, so no
#   prediction_type; ACT_CHUNK, default 100 as ACT's paper, their chunk_size) | dp3 | dp3-color (DP3 on point clouds
#   from the demos' depth, xyz or xyz + RGB; two-arm-lift gets robosuite's table box as the workspace) | rdt-small
#   (multi-view, on data/demos/TASK-mv: transfer-cube's top and wrist views, two-arm-lift's agentview and eye-in-hands); TASK: transfer-cube | two-arm-lift | lift-bag | pull-box
#   GOALS: a goal cache (cogrobot policy goals) to train goal-diffusion on planner goals; the run dir
#   then ends in -planner. INIT: a policy run/model folder to start from (--init-from: fine-tuning, e.g. the
#   real-goal run onto planner goals). TAG: the run dir's suffix (default -planner with GOALS, none without);
#   INIT without GOALS needs one (e.g. TAG=-realft: the real-goal run continued on real goals, the control
#   for the planner-goal fine-tune). STEPS: the step budget (default 30000: until the early stop).
#   EXTRA: more arguments for `cogrobot train policy`, e.g. EXTRA="--set policy.goal_augment=0.5".
#   One torch thread, niced; rerun the same command to resume. Its held-out curve is copied to
#   docs/evals/curves/policy-RUN.{md,json} (scripts/keep_curves.sh).
cd "$(dirname "$0")/.."
export MUJOCO_GL=egl HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
p=$1; t=${2:-transfer-cube}; seed=${3:-0}
dir=runs/results15/policy/$t-$p-s$seed; extra=()
if [ -n "$GOALS" ]; then
  dir=$dir${TAG--planner}; extra=(--set policy.goal_source=planner --set policy.goal_cache=$GOALS)
else
  [ -n "$INIT" ] && [ -z "$TAG" ] && { echo "$0: INIT without GOALS needs TAG (a run dir suffix such as -realft), or it would resume $dir itself"; exit 2; }
  dir=$dir${TAG-}
fi
pol=$p; eps=data/demos/$t
case $p in
  act|goal-act) head=(--set policy.chunk_size=${ACT_CHUNK:-100}) ;;
  dp3|dp3-color)  # issue 17: DP3 on the demos' depth (point clouds in the world frame, cropped to the task's table)
    pol=dp3; head=(--set policy.prediction_type=sample)
    [ $p = dp3-color ] && head+=(--set policy.color=true)
    [ $t = two-arm-lift ] && head+=(--set 'policy.workspace=[-0.45,-0.7,0.81,0.45,0.7,1.6]') ;;
  rdt-small)  # issue 17: the multi-view baseline on the TASK-mv demos (the same episodes with more cameras)
    eps=data/demos/$t-mv; head=(--set policy.prediction_type=sample)
    case $t in
      transfer-cube) head+=(--set 'policy.extra_views=[top,left_wrist,right_wrist]') ;;
      two-arm-lift) head+=(--set 'policy.extra_views=[agentview,robot0_eye_in_hand,robot1_eye_in_hand]') ;;
      *) echo "$0: rdt-small has no views for $t"; exit 2 ;;
    esac ;;
  *) head=(--set policy.prediction_type=sample) ;;
esac
[ -d $eps ] || { echo "$0: no demos in $eps"; exit 2; }
# a finished training (its summary at STEPS, or stopped early by patience) is not resumed again: a resume at its
# last step would only rewrite its summary (and the cost it records)
sum=$dir/train/policy/summary.json
[ -f $sum ] && .venv/bin/python -c "import json,sys; s=json.load(open('$sum')); sys.exit(0 if s['steps'] >= ${STEPS:-30000} or (s.get('validation') or {}).get('stopped') else 1)" \
  && { echo "$dir: trained (summary.json)"; scripts/keep_curves.sh $dir policy-$(basename $dir); exit 0; }
resume=""; ls $dir/train/policy/checkpoints/*/ >/dev/null 2>&1 && resume=--resume
[ -n "$INIT" ] && [ -z "$resume" ] && extra+=(--init-from $INIT)
mkdir -p runs/logs
/usr/bin/time -v nice -n 10 .venv/bin/cogrobot --threads 1 train policy --episodes $eps --run-dir $dir \
  --policy $pol $resume --steps ${STEPS:-30000} --set seed=$seed "${extra[@]}" \
  "${head[@]}" --set train.per_task.policy.batch_size=16 \
  --set policy.val_fraction=0.1 --set train.eval_every=500 --set train.patience=6 --set train.checkpoint_every=500 $EXTRA \
  >> runs/logs/policy-$(basename $dir).log 2>&1 || exit $?
scripts/keep_curves.sh $dir policy-$(basename $dir)  # its held-out curve, to commit
