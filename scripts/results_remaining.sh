#!/bin/bash
# What is still to run for issues 15 and 17, in lanes of one torch thread each, each lane starting from a checkout
# with no runs/ or data/ (only what git holds outlives a checkout here; rows come out in docs/evals/ to commit).
# Every step resumes (trainings from their newest checkpoint) or is skipped when done (a row with its eval.json),
# so a killed lane is restarted by the same command. Run the two lanes of a pair at once on a 2-core machine:
#   scripts/results_remaining.sh issue15-tc-s1-a &   scripts/results_remaining.sh issue15-tc-s1-b &
# issue17-tal, issue17-tc: only issue 17's rows that no session has run yet (DP3 with colour on two-arm-lift,
#   rdt-small on both), in two lanes of about equal length, for a checkout whose runs/ and data/ are gone.
#   rdt-small trains RDT_STEPS (default 3000: at about 1.45 s a step beside another job, 75 min, what leaves a session
#   time for its rows; constant learning rate after warm-up, so a budget can be extended by --resume).
# issue15-*-a and -b: issue 15's remaining work in packages of two lanes (run a and b at once, one per core), each
#   from a checkout with no runs/ or data/ and each about one session long on two cores: transfer-cube's second
#   training seed (tc-s1; its controls, ACT as long and DP, the baseline, are the one lane tc-s1-controls); goal-act's
#   SFT-goal and oracle rows for one TASK (sft-oracle); item 5's video ablation over 3 seeds for one TASK (video).
#   Rows come out in docs/evals/ to commit. issue15-curves (one lane): the planner trained until its held-out
#   scores stop improving (item 3's learning curves for text-to-flow and flow-to-video), then its goal-act row;
#   issue15-curves-sft (one lane, beside it or after): its SFT twin trained the same way, then the two compared.
# A missing demonstration set is recorded first (the same seeds 0-99, so the same episodes as every earlier row:
# the simulators are deterministic); two-arm-lift's one set has geometry and the three extra cameras, and
# data/demos/two-arm-lift-mv is a link to it. A recorded set is checked bitwise against its committed digest
# (docs/evals/demos/TASK.sha256, scripts/demos_digest.py).
cd "$(dirname "$0")/.."
set -e
# this checkout's code, not the one the venv's editable install maps cogrobot to: a lane run from a worktree
# (with .venv linked to another checkout's) runs the code of its commit while that checkout moves on
export PYTHONPATH="$PWD:$PWD/plugins_contrib/cogrobot-film${PYTHONPATH:+:$PYTHONPATH}"
P=runs/results15/policy
wait_for() { until [ -e "$1" ]; do sleep 60; done; }  # a file the lane beside this one makes
demos() {  # TASK: record data/demos/TASK (and TASK-mv) unless present
  local cams sim
  case $1 in
    two-arm-lift) cams=agentview,robot0_eye_in_hand,robot1_eye_in_hand; sim=robosuite ;;
    transfer-cube) cams=top,left_wrist,right_wrist; sim=aloha ;;
    *) echo "$0: TASK '$1' is not two-arm-lift or transfer-cube"; exit 2 ;;
  esac
  [ -f data/demos/$1/episode_0099.hdf5 ] && [ -e data/demos/$1-mv ] && return 0  # a killed recording resumes
  mkdir -p data/demos runs/logs
  MUJOCO_GL=egl OMP_NUM_THREADS=1 /usr/bin/time -v nice -n 10 .venv/bin/cogrobot --threads 1 sim demos --sim $sim \
    --task $1 --episodes 100 --geometry --extra-cameras $cams --out data/demos/$1 >> runs/logs/demos-$1.log 2>&1
  [ -e data/demos/$1-mv ] || ln -s $1 data/demos/$1-mv
  # the same episodes as every earlier row? checked against the committed digest (written where there is none)
  local digest=docs/evals/demos/$1.sha256
  if [ -f $digest ]; then
    .venv/bin/python scripts/demos_digest.py data/demos/$1 --check $digest >> runs/logs/demos-$1.log 2>&1 \
      || echo "$0: data/demos/$1 differs from $digest (see runs/logs/demos-$1.log): rows from it are not on the same episodes"
  else mkdir -p docs/evals/demos && .venv/bin/python scripts/demos_digest.py data/demos/$1 --out $digest; fi
}
case $1 in issue15-sft-oracle-*|issue15-video-*|issue15-curves*) : "${TASK:?$0 $1 needs TASK=two-arm-lift or TASK=transfer-cube}" ;; esac
case $1 in
  issue17-tal)  # DP3 with colour and its row (unless its row is committed in docs/evals), then rdt-small and its row
    demos two-arm-lift
    if [ ! -f docs/evals/two-arm-lift-10x10/dp3-color.json ]; then
      STEPS=6000 scripts/results15_policy.sh dp3-color two-arm-lift 0
      scripts/results15_closed_loop.sh two-arm-lift 10 10 dp3-color
    fi
    STEPS=${RDT_STEPS:-3000} scripts/results15_policy.sh rdt-small two-arm-lift 0
    scripts/results15_closed_loop.sh two-arm-lift 10 10 rdt ;;
  issue17-tc)  # beside issue17-tal: rdt-small and its row
    demos transfer-cube
    STEPS=${RDT_STEPS:-3000} scripts/results15_policy.sh rdt-small transfer-cube 0
    scripts/results15_closed_loop.sh transfer-cube 10 10 rdt ;;
  issue15-tc-s1-a)  # with issue15-tc-s1-b beside it: transfer-cube's second training seed (ACT, CogRobot) from
    # nothing: the demos, the seed-0 flow planner (as seed 0's CogRobot row), then the CogRobot row
    demos transfer-cube
    OVER=conditioner=concat scripts/results15_video.sh transfer-cube 1
    wait_for $P/transfer-cube-goal-act-s1-ft/train/policy/summary.json
    wait_for runs/results15/closed-loop/transfer-cube-10x10-s1/act/eval.json
    SEED=1 BASELINE="ACT (temporal ensembling)" scripts/results15_closed_loop.sh transfer-cube 10 10 act gact-flow ;;
  issue15-tc-s1-b)  # ACT seed 1, goal-act fine-tuned from it, the ACT row
    wait_for data/demos/transfer-cube-mv
    STEPS=4500 EXTRA="--set train.export=last --set train.patience=20" scripts/results15_policy.sh act transfer-cube 1
    STEPS=2000 TAG=-ft INIT=$P/transfer-cube-act-s1/train/policy/model EXTRA="--set train.export=last" \
      scripts/results15_policy.sh goal-act transfer-cube 1
    SEED=1 BASELINE="ACT (temporal ensembling)" scripts/results15_closed_loop.sh transfer-cube 10 10 act ;;
  issue15-tc-s1-controls)  # the seed-1 rows' controls (one lane, after issue15-tc-s1-b): ACT continued as long as
    # goal-act (seed 0's act-ft recipe) and its row, then DP at training seed 1 (seed 0's recipe) and its row, the
    # paired baseline of the seed-1 table; that table is written again with every seed-1 row
    demos transfer-cube
    wait_for $P/transfer-cube-act-s1/train/policy/summary.json
    STEPS=2000 TAG=-ft INIT=$P/transfer-cube-act-s1/train/policy/model EXTRA="--set train.export=last" \
      scripts/results15_policy.sh act transfer-cube 1
    SEED=1 BASELINE="ACT (temporal ensembling)" scripts/results15_closed_loop.sh transfer-cube 10 10 act-ft
    STEPS=6000 scripts/results15_policy.sh diffusion-policy transfer-cube 1
    SEED=1 scripts/results15_closed_loop.sh transfer-cube 10 10 dp ;;
  issue15-sft-oracle-a)  # TASK=...; with issue15-sft-oracle-b beside it: goal-act's SFT-goal and flow-route rows
    # (the seed-0 planner pair of the video ablation, SFT twin and flow route, made unless made) and, from lane b,
    # its oracle row: the three goal sources on one policy, the seed-0 goal-act recipe of docs/results.md
    demos $TASK
    scripts/results15_video.sh $TASK 1
    wait_for $P/$TASK-goal-act-s0-ft/train/policy/summary.json
    scripts/results15_closed_loop.sh $TASK 10 10 gact-sft gact-flow ;;
  issue15-sft-oracle-b)  # ACT seed 0 (4500 steps, last weights), goal-act fine-tuned from it, the oracle row
    wait_for data/demos/$TASK-mv
    STEPS=4500 EXTRA="--set train.export=last" scripts/results15_policy.sh act $TASK 0
    STEPS=2000 TAG=-ft INIT=$P/$TASK-act-s0/train/policy/model EXTRA="--set train.export=last" \
      scripts/results15_policy.sh goal-act $TASK 0
    scripts/results15_closed_loop.sh $TASK 10 10 gact-oracle ;;
  issue15-curves)  # TASK=...; item 3 for the planner, one lane: text-to-flow, then flow-to-video, scored on the held-out
    # clips every 500 steps (EPE; PSNR from the ground-truth flow) until 4 scores in a row without improvement (at
    # most 9000 steps), the best weights kept; the video ablation's prepared clips and autoencoder are reused (its
    # --out is this run's output_dir). Then goal-act with goals from it, the row gact-curves; that policy is
    # issue15-sft-oracle-b's (from a checkout without it, run that lane beside this one, TASK the same).
    demos $TASK
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 /usr/bin/time -v nice -n 10 .venv/bin/cogrobot --threads 1 run \
      --config configs/$TASK.yaml --set output_dir=runs/results15/video --run-dir runs/results15/curves/$TASK \
      --set train.steps=9000 --set train.eval_every=500 --set train.patience=4 --set train.per_task.autoencoder.steps=800 \
      --set train.per_task.autoencoder.eval_every=0 --set train.per_task.autoencoder.patience=0 \
      >> runs/logs/curves-$TASK.log 2>&1
    scripts/keep_curves.sh runs/results15/curves/$TASK curves-$TASK
    wait_for $P/$TASK-goal-act-s0-ft/train/policy/summary.json
    scripts/results15_closed_loop.sh $TASK 10 10 gact-curves ;;
  issue15-curves-sft)  # TASK=...; item 3's SFT twin of issue15-curves: conditioner none, the same budget, held-out
    # scoring (its PSNR) and patience, the same autoencoder; then both planners trained to their held-out best scored
    # on 64 validation clips, flow against SFT paired per clip (ablation_rescore.py over links laid out as an
    # ablation's runs), the table copied to docs/evals/video/curves-TASK-64clips.*
    demos $TASK
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 /usr/bin/time -v nice -n 10 .venv/bin/cogrobot --threads 1 run \
      --config configs/$TASK.yaml --conditioner none --set output_dir=runs/results15/video \
      --run-dir runs/results15/curves/$TASK-sft \
      --set train.steps=9000 --set train.eval_every=500 --set train.patience=4 --set train.per_task.autoencoder.steps=800 \
      --set train.per_task.autoencoder.eval_every=0 --set train.per_task.autoencoder.patience=0 \
      >> runs/logs/curves-$TASK-sft.log 2>&1
    scripts/keep_curves.sh runs/results15/curves/$TASK-sft curves-$TASK-sft
    wait_for runs/results15/curves/$TASK/metrics.json  # the flow route of issue15-curves, scored
    pair=runs/results15/curves-pair/$TASK
    mkdir -p $pair/conditioner-concat $pair/conditioner-none
    ln -sfn "$PWD/runs/results15/curves/$TASK" $pair/conditioner-concat/seed0
    ln -sfn "$PWD/runs/results15/curves/$TASK-sft" $pair/conditioner-none/seed0
    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python scripts/ablation_rescore.py runs/results15/curves-pair $TASK --clips 64 \
      --out runs/results15/curves64 >> runs/logs/curves-$TASK-rescore.log 2>&1
    mkdir -p docs/evals/video
    for f in md json; do cp runs/results15/curves64/$TASK.$f docs/evals/video/curves-$TASK-64clips.$f; done ;;
  issue15-tal-20seeds)  # two-arm-lift's seed-0 near miss (goal-act retrained, session 18: +10.0 [-0.7, +20.7] to DP
    # on 10 x 10) measured on twice the simulator seeds (seeds 0-9 are the 10 x 10 protocol's own episodes), from a
    # checkout with no runs/: three lanes at once on 2 cores (the planner and the policy lanes end first, so the
    # cores stay busy). This one: DP by session 8's recipe, then its row on 20 seeds x 10 runs
    demos two-arm-lift
    STEPS=6000 scripts/results15_policy.sh diffusion-policy two-arm-lift 0
    scripts/results15_closed_loop.sh two-arm-lift 20 10 dp ;;
  issue15-tal-20seeds-planner)  # beside issue15-tal-20seeds: the seed-0 flow planner (the video ablation's flow run)
    wait_for data/demos/two-arm-lift-mv
    OVER=conditioner=concat scripts/results15_video.sh two-arm-lift 1 ;;
  issue15-tal-20seeds-policy)  # beside them: ACT seed 0 and goal-act fine-tuned from it (session 18's recipe), then
    # the CogRobot row on 20 x 10 once the planner lane's run is scored
    wait_for data/demos/two-arm-lift-mv
    STEPS=4500 EXTRA="--set train.export=last" scripts/results15_policy.sh act two-arm-lift 0
    STEPS=2000 TAG=-ft INIT=$P/two-arm-lift-act-s0/train/policy/model EXTRA="--set train.export=last" \
      scripts/results15_policy.sh goal-act two-arm-lift 0
    wait_for runs/results15/video/two-arm-lift/conditioner-concat/seed0/metrics.json
    scripts/results15_closed_loop.sh two-arm-lift 20 10 gact-flow ;;
  issue15-video-a|issue15-video-b)  # TASK=...; both lanes at once: item 5's video ablation, 3 seeds, as two
    # ablate shards on one --out (a stage both need is made once); the lane that finishes second writes the table
    i=0; [ $1 = issue15-video-b ] && i=1
    if [ $i = 0 ]; then demos $TASK; else wait_for data/demos/$TASK-mv; fi
    LOG_SUFFIX=-shard$i scripts/results15_video.sh $TASK 3 --shard $i/2
    touch runs/results15/video/$TASK-shard$i.done
    [ -f runs/results15/video/$TASK-shard$((1 - i)).done ] || exit 0
    scripts/results15_video.sh $TASK 3
    mkdir -p docs/evals/video  # the table to commit (runs/ does not outlive a checkout)
    for f in md json; do cp runs/results15/video/ablation.$f docs/evals/video/ablation-$TASK-3seeds.$f; done ;;
  *) echo "usage: [TASK=two-arm-lift|transfer-cube] $0 issue17-tal|issue17-tc | issue15-tc-s1-a|b | issue15-tc-s1-controls |"\
       "issue15-sft-oracle-a|b | issue15-video-a|b | issue15-curves | issue15-curves-sft | issue15-tal-20seeds[-planner|-policy]"; exit 2 ;;
esac
