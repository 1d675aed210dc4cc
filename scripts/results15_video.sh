#!/bin/bash
# Issue 15 items 3 and 5: the video ablation (SFT = conditioner none, flow = concat) on the 100 demos of
# each task with today's settings (configs/TASK.yaml), SEEDS seeds; resumable (stages already done are
# reused when their recorded outputs match their digests). One torch thread, niced. LOG_SUFFIX: appended to the
# log's name (runs/logs/video-TASK.log), e.g. per ablate shard.
# Usage: [OVER=conditioner=concat] scripts/results15_video.sh TASK [SEEDS] [extra --set ...]   (two-arm-lift | transfer-cube)
cd "$(dirname "$0")/.."
export MUJOCO_GL=egl HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
t=$1; seeds=${2:-1}; shift; shift
mkdir -p runs/logs
/usr/bin/time -v nice -n 10 .venv/bin/cogrobot --threads 1 ablate configs/$t.yaml \
  --over ${OVER:-conditioner=none,concat} --seeds $seeds --out runs/results15/video "$@" \
  >> runs/logs/video-$t${LOG_SUFFIX:-}.log 2>&1 || exit $?
scripts/keep_curves.sh runs/results15/video/$t video-$t  # the trainings that scored held-out data, to commit
