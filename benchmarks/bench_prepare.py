"""Benchmark ``prepare_dataset``: clips/s for dis and raft-small with 1 and 2 workers, against bare estimator calls.

Prints, per estimator: the bare estimator rate (the same clips' f_{0->i} computed in one process, one
torch and one OpenCV thread as in a prepare worker, no I/O), the pipeline rate with 1 and 2 workers
(hashing inputs, reading HDF5, resizing, flow, filter, encode, write, content hash), the ratio
pipeline(1 worker) / bare (target >= 0.85) and 2 workers / 1 worker (target >= 1.7). With 1 worker,
prepare's helper thread reads the next episode and hashes written rows beside the estimator (see
docs/data.md), so "1 worker" is one estimator thread, not one core: the 2 / 1 ratio keeps that
honest. raft-small uses random weights here: its speed does not depend on the weights' values.

    .venv/bin/python benchmarks/bench_prepare.py            # 8 episodes, 64x64 (the reported numbers)
    .venv/bin/python benchmarks/bench_prepare.py --quick    # tiny sizes: checks that it runs

Run on an idle machine: on a shared CPU the ratios, not the absolute rates, are the meaningful part.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path


def make_episodes(folder: Path, n: int, steps: int, size: int) -> None:
    from cogrobot.data.episodes import write_episode
    from cogrobot.data.synthetic import synthetic_episode

    for i in range(n):
        write_episode(
            folder / f"ep{i:03d}.hdf5", synthetic_episode(steps=steps, size=size, velocity=(1 + 0.1 * i, 0.5), seed=i)
        )


def cut_clips(folder: Path, cfg) -> list:
    """The (17, S, S, 3) clips prepare cuts from the episodes in ``folder``, frames loaded and resized."""
    from cogrobot.data.clips import clip_indices, clip_starts, resize_frames
    from cogrobot.data.episodes import list_episodes, read_episode

    clips = []
    for p in list_episodes(folder):
        frames = resize_frames(read_episode(p).camera(), cfg.size)
        for s in clip_starts(len(frames), cfg.num_frames, cfg.interval, cfg.stride):
            clips.append(frames[clip_indices(s, cfg.num_frames, cfg.interval)])
    return clips


def bare_rate(folder: Path, cfg, flow: dict) -> tuple[float, int]:
    """Clips/s of the estimator alone on the very clips prepare cuts (frames loaded beforehand)."""
    import cv2
    import torch

    from cogrobot.registry import get_registry

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    clips = cut_clips(folder, cfg)
    spec = dict(flow)
    est = get_registry().build("flow", spec.pop("type"), spec)
    est.from_first(clips[0])  # warm-up
    t0 = time.perf_counter()
    for c in clips:
        est.from_first(c)
    return len(clips) / (time.perf_counter() - t0), len(clips)


def pipeline_rate(folder: Path, cfg, flow: dict, workers: int) -> tuple[float, int]:
    from cogrobot.data.prepare import prepare_dataset

    out = Path(tempfile.mkdtemp(prefix="bench-prepare-"))
    try:
        t0 = time.perf_counter()
        s = prepare_dataset(folder, out, cfg.model_copy(update={"workers": workers}), flow, progress=False)
        dt = time.perf_counter() - t0
    finally:
        shutil.rmtree(out, ignore_errors=True)
    n = sum(s["clips"].values()) + sum(s["filtered_low_motion"].values())
    return n / dt, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes, to check the script runs")
    ap.add_argument("--episodes", type=int, default=None, help="number of synthetic episodes")
    ap.add_argument("--size", type=int, default=None, help="frame size")
    ap.add_argument("--steps", type=int, default=None, help="steps per synthetic episode")
    ap.add_argument("--flows", default="dis,raft-small", help="comma-separated estimators")
    ap.add_argument("--device", default="cpu", help="torch device for raft-small, e.g. cuda")
    args = ap.parse_args()
    from cogrobot.data.config import DataConfig

    n_eps = args.episodes or (4 if args.quick else 8)
    size = args.size or (32 if args.quick else 64)
    steps = args.steps or (37 if args.quick else 61)
    cfg = DataConfig(size=size, val_fraction=0.0, min_motion=0.0)
    specs = {
        "dis": {"type": "dis"},
        "raft-small": {
            "type": "raft-small",
            "random_init": True,
            "num_flow_updates": 2 if args.quick else 12,
            "device": args.device,
        },
    }
    tmp = Path(tempfile.mkdtemp(prefix="bench-eps-"))
    try:
        make_episodes(tmp, n_eps, steps, size * 2)
        print(f"{n_eps} episodes x {steps} steps, frames {size * 2}px -> {size}px, 17-frame clips")
        print(f"{'flow':<11}{'clips':>6}{'bare/s':>9}{'1w/s':>9}{'2w/s':>9}{'1w/bare':>9}{'2w/1w':>8}")
        for name in args.flows.split(","):
            flow = specs[name]
            bare, n = bare_rate(tmp, cfg, flow)
            one, _ = pipeline_rate(tmp, cfg, flow, 1)
            two, _ = pipeline_rate(tmp, cfg, flow, 2)
            print(f"{name:<11}{n:>6}{bare:>9.2f}{one:>9.2f}{two:>9.2f}{one / bare:>9.2f}{two / one:>8.2f}")
        print("targets: 1w/bare >= 0.85, 2w/1w >= 1.7 (on 2 idle cores)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
