#!/bin/bash
# Issue 15: everything still to run, in two lanes of one torch thread each (start both, each resumes
# what is done): `scripts/results15_next.sh video &` and `scripts/results15_next.sh policy &`.
# video lane: the SFT planner of two-arm-lift, both planners of transfer-cube, then seeds 1 and 2.
# policy lane: the two-arm-lift policies to their early stop, the flow route's goal cache on the
# two-arm-lift demos (every 16 steps, the eval's replanning), goal-diffusion on those planner goals,
# then the closed-loop table at 10 seeds x 10 runs (rows DP, flow route, SFT goals, oracle goals).
cd "$(dirname "$0")/.."
set -e
case $1 in
  video)
    OVER=conditioner=none scripts/results15_video.sh two-arm-lift 1
    scripts/results15_video.sh transfer-cube 1
    scripts/results15_video.sh two-arm-lift 3
    scripts/results15_video.sh transfer-cube 3 ;;
  policy)
    scripts/results15_policy.sh diffusion-policy two-arm-lift 0
    scripts/results15_policy.sh goal-diffusion two-arm-lift 0
    g=runs/results15/goals/two-arm-lift
    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/cogrobot --threads 1 policy goals \
      --planner runs/results15/video/two-arm-lift/conditioner-concat/seed0 \
      --episodes data/demos/two-arm-lift --out $g --every 16 >> runs/logs/goals-two-arm-lift.log 2>&1
    GOALS=$g scripts/results15_policy.sh goal-diffusion two-arm-lift 0
    scripts/results15_closed_loop.sh two-arm-lift 10 10 ;;
  *) echo "usage: $0 video|policy"; exit 2 ;;
esac
