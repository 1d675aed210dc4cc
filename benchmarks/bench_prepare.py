"""Benchmark ``prepare_dataset``: clips/s for dis and raft-small with 1 and 2 workers, against bare estimator calls.

Prints, per estimator: the bare estimator rate (the same clips' f_{0->i} computed in one process, one
torch and one OpenCV thread as in a prepare worker, no I/O), the pipeline rate with 1 and 2 workers
(hashing inputs, reading HDF5, resizing, flow, filter, encode, write, content hash), the ratio
pipeline(1 worker) / bare (target >= 0.85) and 2 workers / 1 worker (target >= 1.7). With 1 worker,
prepare's helper thread reads the next episode and hashes written rows beside the estimator (see
docs/data.md), so "1 worker" is one estimator thread, not one core: the 2 / 1 ratio keeps that
honest. raft-small uses random weights here: its speed does not depend on the weights' values.

The synthetic episodes have 155 steps (the length of the shortest demonstrations the simulators
write here, two-arm-lift's; transfer-cube's have 310) with 128 px frames resized to 64 px: 16 of
them for dis (496 clips, so a run lasts seconds, not a fraction of one), 2 for raft-small (62 clips;
it is 200 times slower per clip). ``--steps 61 --episodes 8`` is the workload of the first reports
(64 dis clips of episodes shorter than any real one, so per-episode costs weigh 4 times as much).

    .venv/bin/python benchmarks/bench_prepare.py            # the reported numbers
    .venv/bin/python benchmarks/bench_prepare.py --quick    # tiny sizes: checks that it runs

Run on an idle machine: on a shared CPU the ratios, not the absolute rates, are the meaningful part.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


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


def build_flow(flow: dict):
    """The estimator of a spec such as ``{"type": "dis", "preset": "fast"}``, built through the registry."""
    from cogrobot.registry import get_registry

    spec = dict(flow)
    return get_registry().build("flow", spec.pop("type"), spec)


def bare_rate(folder: Path, cfg, flow: dict) -> tuple[float, int]:
    """Clips/s of the estimator alone on the very clips prepare cuts (frames loaded beforehand)."""
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    clips = cut_clips(folder, cfg)
    est = build_flow(flow)
    est.from_first(clips[0])  # warm-up
    t0 = time.perf_counter()
    for c in clips:
        est.from_first(c)
    return len(clips) / (time.perf_counter() - t0), len(clips)


def pipeline_rate(folder: Path, cfg, flow: dict, workers: int) -> tuple[float, int]:
    from cogrobot.data.prepare import prepare_dataset

    out = Path(tempfile.mkdtemp(prefix="bench-prepare-"))
    try:
        t0 = time.perf_counter()  # building the estimator counts, as prepare built its workers' own before
        s = prepare_dataset(folder, out, cfg.model_copy(update={"workers": workers}), build_flow(flow), progress=False)
        dt = time.perf_counter() - t0
    finally:
        shutil.rmtree(out, ignore_errors=True)
    n = sum(s["clips"].values()) + sum(s["filtered_low_motion"].values())
    return n / dt, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes, to check the script runs")
    ap.add_argument("--episodes", type=int, default=None, help="synthetic episodes for dis (raft-small: 1/8 of them)")
    ap.add_argument("--size", type=int, default=None, help="frame size")
    ap.add_argument("--steps", type=int, default=None, help="steps per synthetic episode")
    ap.add_argument("--flows", default="dis,raft-small", help="comma-separated estimators")
    ap.add_argument("--device", default="cpu", help="torch device for raft-small, e.g. cuda")
    ap.add_argument(
        "--rounds", type=int, default=None, help="bare / 1w / 2w rounds per estimator (dis 3, raft-small 1)"
    )
    args = ap.parse_args()
    from cogrobot.config.data import DataConfig

    n_eps = args.episodes or (4 if args.quick else 16)
    size = args.size or (32 if args.quick else 64)
    steps = args.steps or (37 if args.quick else 155)
    cfg = DataConfig(size=size, val_fraction=0.0, min_motion=0.0)
    specs = {
        "dis": ({"type": "dis"}, n_eps),
        "raft-small": (
            {
                "type": "raft-small",
                "random_init": True,
                "num_flow_updates": 2 if args.quick else 12,
                "device": args.device,
            },
            max(1, n_eps // 8),
        ),
    }
    tmp = Path(tempfile.mkdtemp(prefix="bench-eps-"))
    try:
        (tmp / "all").mkdir()
        make_episodes(tmp / "all", n_eps, steps, size * 2)
        print(f"synthetic episodes x {steps} steps, frames {size * 2}px -> {size}px, 17-frame clips")
        print(f"{'flow':<11}{'eps':>4}{'clips':>6}{'bare/s':>9}{'1w/s':>9}{'2w/s':>9}{'1w/bare':>9}{'2w/1w':>8}")
        for name in args.flows.split(","):
            flow, k = specs[name]
            folder = tmp / "all" if k == n_eps else tmp / name  # a subset: links to the first k episodes
            if not folder.exists():
                folder.mkdir()
                for p in sorted((tmp / "all").glob("ep*.hdf5"))[:k]:
                    (folder / p.name).symlink_to(p)
            rows = []
            for _ in range(args.rounds or (3 if name == "dis" and not args.quick else 1)):
                bare, n = bare_rate(folder, cfg, flow)
                one, _ = pipeline_rate(folder, cfg, flow, 1)
                two, _ = pipeline_rate(folder, cfg, flow, 2)
                rows.append((bare, one, two, one / bare, two / one))
                print(f"{name:<11}{k:>4}{n:>6}" + "".join(f"{v:>9.2f}" for v in rows[-1][:4]) + f"{rows[-1][4]:>8.2f}")
            if len(rows) > 1:  # the median of each column over the rounds, and the ratios' range
                med = np.median(np.asarray(rows), axis=0)
                lo, hi = np.min(rows, axis=0), np.max(rows, axis=0)
                print(f"{'  median':<21}" + "".join(f"{v:>9.2f}" for v in med[:4]) + f"{med[4]:>8.2f}")
                print(f"  over {len(rows)} rounds: 1w/bare {lo[3]:.2f}-{hi[3]:.2f}, 2w/1w {lo[4]:.2f}-{hi[4]:.2f}")
        print("targets: 1w/bare >= 0.85, 2w/1w >= 1.7 (on 2 idle cores)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
