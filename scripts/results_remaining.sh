#!/bin/bash
# What is still to run for issues 15 and 17 after session 14, in lanes of one torch thread each; every step
# resumes (trainings from their newest checkpoint) or is skipped when done (a row with its eval.json), so a
# killed lane is restarted by the same command. Start two lanes at a time on a 2-core machine:
#   scripts/results_remaining.sh issue15 &   scripts/results_remaining.sh issue17 &   then   ... video
# issue15: two-arm-lift's second training seed rows (DP, ACT, CogRobot with goal-act), transfer-cube's second
#   seed of the goal-act recipe (ACT 4500 steps, last weights; goal-act fine-tuned 2000 steps from it) and its
#   rows (ACT, CogRobot; no DP: seed 0's DP is 0/100), then goal-act's SFT and oracle rows at 10 x 10 on both.
# issue17: DP3 on two-arm-lift and DP3 with colour on both tasks (6000 steps each), rdt-small on both tasks'
#   multi-view demos (data/demos/TASK-mv, 6000 steps), each row right after its training; then the table
#   (scripts/results17_table.sh).
# video: issue 15 item 5, the video ablation's training seeds 1 and 2 on both tasks (seed 0's stages reused).
cd "$(dirname "$0")/.."
set -e
P=runs/results15/policy
case $1 in
  issue15)
    STEPS=4500 EXTRA="--set train.export=last" scripts/results15_policy.sh act two-arm-lift 1
    STEPS=2000 TAG=-ft INIT=$P/two-arm-lift-act-s1/train/policy/model EXTRA="--set train.export=last" \
      scripts/results15_policy.sh goal-act two-arm-lift 1
    SEED=1 scripts/results15_closed_loop.sh two-arm-lift 10 10 dp act gact-flow
    STEPS=4500 EXTRA="--set train.export=last --set train.patience=20" scripts/results15_policy.sh act transfer-cube 1
    STEPS=2000 TAG=-ft INIT=$P/transfer-cube-act-s1/train/policy/model EXTRA="--set train.export=last" \
      scripts/results15_policy.sh goal-act transfer-cube 1
    SEED=1 BASELINE="ACT (temporal ensembling)" scripts/results15_closed_loop.sh transfer-cube 10 10 act gact-flow
    scripts/results15_closed_loop.sh two-arm-lift 10 10 gact-sft gact-oracle
    scripts/results15_closed_loop.sh transfer-cube 10 10 gact-sft gact-oracle ;;
  issue17)
    STEPS=6000 scripts/results15_policy.sh dp3 two-arm-lift 0
    scripts/results15_closed_loop.sh two-arm-lift 10 10 dp3
    for t in transfer-cube two-arm-lift; do
      STEPS=6000 scripts/results15_policy.sh dp3-color $t 0
      scripts/results15_closed_loop.sh $t 10 10 dp3-color
    done
    for t in transfer-cube two-arm-lift; do
      STEPS=6000 scripts/results15_policy.sh rdt-small $t 0
      scripts/results15_closed_loop.sh $t 10 10 rdt
    done
    scripts/results17_table.sh ;;
  video)  # each ablation writes runs/results15/video/ablation.{md,json}: kept per task
    for t in two-arm-lift transfer-cube; do
      scripts/results15_video.sh $t 3
      for f in md json; do cp runs/results15/video/ablation.$f runs/results15/video/ablation-$t-3seeds.$f; done
    done ;;
  *) echo "usage: $0 issue15 | issue17 | video"; exit 2 ;;
esac
