"""Core time per clip of ``prepare_dataset`` (load-independent), against the bare estimator, plus a profile.

Wall-clock rates (``bench_prepare.py``) need an idle machine; CPU time does not. This prints, for
the same synthetic episodes as the benchmark:

- ``bare``: process CPU time per clip of ``from_first`` alone (one torch and one OpenCV thread);
- ``1w`` / ``2w``: CPU time per clip of a whole ``prepare_dataset`` run (this process and its
  workers, ``getrusage`` SELF + CHILDREN), and ``o``, what it spends beyond the estimator;
- the ratios those times predict on 2 idle cores: 1w/bare = d / (d + o) when one worker uses one
  core (the helper thread can only make it better), 2w/1w = 2 (d + o1) / (d + o2) at most;
- with ``--profile``, where that time goes: a cProfile (CPU-time clock) of a 1-worker run in which
  the helper thread's work runs in line, grouped into stages, in ms per clip.

    OMP_NUM_THREADS=1 nice -n 15 .venv/bin/python benchmarks/profile_prepare.py --profile
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPLAY = None
sys.path.insert(0, str(Path(__file__).parent))
from bench_prepare import build_flow, cut_clips, make_episodes  # noqa: E402


def _cpu() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def bare_cpu(folder: Path, cfg, flow: dict, repeat: int) -> tuple[float, int]:
    """CPU seconds per clip of the estimator alone on the clips prepare cuts (best of ``repeat``)."""
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    clips = cut_clips(folder, cfg)
    est = build_flow(flow)
    global REPLAY
    REPLAY = est.from_first(clips[len(clips) // 2])
    best = float("inf")
    for _ in range(repeat):
        t0 = time.process_time()
        for c in clips:
            est.from_first(c)
        best = min(best, time.process_time() - t0)
    return best / len(clips), len(clips)


def _replay(flow):
    """A stand-in DIS estimator that returns a copy of one real flow for every clip: prepare minus the estimator.

    It keeps DIS's name, config and ``gil_free``, and its copies (one per worker thread) replay too.
    """
    from cogrobot.plugins.flow_opencv import DISFlow

    class Replay(DISFlow):
        def from_first(self, frames):
            return flow.copy()

        def clips_from_first(self, frames, clips):
            for _ in clips:
                yield flow.copy()

    return Replay()


def pipeline_cpu(folder: Path, cfg, flow: dict, workers: int, repeat: int, replay=None) -> tuple[float, float]:
    """(CPU seconds, wall seconds) per clip of a whole prepare run with ``workers`` (best CPU of ``repeat``).

    ``replay`` (a flow array): the estimator is replaced by :func:`_replay`'s, so the time is ``o`` alone.
    """
    from cogrobot.data.prepare import prepare_dataset

    best = (float("inf"), 0.0)
    for _ in range(repeat):
        out = Path(tempfile.mkdtemp(prefix="prof-prepare-"))
        try:
            c0, t0 = _cpu(), time.perf_counter()
            est = build_flow(flow) if replay is None else _replay(replay)
            s = prepare_dataset(folder, out, cfg.model_copy(update={"workers": workers}), est, progress=False)
            c1, t1 = _cpu(), time.perf_counter()
        finally:
            shutil.rmtree(out, ignore_errors=True)
        n = sum(s["clips"].values()) + sum(s["filtered_low_motion"].values())
        best = min(best, ((c1 - c0) / n, (t1 - t0) / n))
    return best


#: Stage -> substrings of cProfile's "file:line(function)" keys; the first match wins, the rest is "other".
STAGES = {
    "estimator (DIS calc + gray)": ["calc'", "cvtColor", "from_first", "flow_opencv"],
    "read + inflate (h5py, libdeflate)": [
        "deflate",
        "zlib",
        "read_direct_chunk",
        "h5py",
        "episodes.py",
        "frames.py",
    ],
    "resize": ["resize"],
    "flow encode (video)": ["cartToPolar", "flowviz", "multiply", "take'", "numpy.ufunc' objects>", "minimum"],
    "hash (inputs + rows)": [
        "xxh3",
        "xxhash",
        "sha256",
        "blake2",
        "sha1",
        "hexdigest",
        "update' of '_hashlib",
        "hash_files",
    ],
    "motion / magnitude / int16": ["percentile", "partition", "motion_of", "flow_magnitude", "rint", "sqrt"],
    "write (npy, npz, mmap)": ["write'", "savez", "save'", "format.py", "memmap", "zipfile", "npyio", "truncate"],
}


def stage_times(folder: Path, cfg, flow: dict, n_clips: int, workers: int, replay) -> tuple[float, float]:
    """CPU time (thread clock, no profiler) of each part of each stage, and of the rest of prepare, in ms per clip."""
    import threading

    from cogrobot.data.flow_stage import FlowStage
    from cogrobot.data.write_stage import WriteStage

    spent: dict[str, float] = {}
    lock = threading.Lock()

    def timed(name, fn):
        def wrapper(*a):
            t0 = time.thread_time()
            try:
                return fn(*a)
            finally:
                with lock:
                    spent[name] = spent.get(name, 0.0) + time.thread_time() - t0

        return wrapper

    stages = (("stage 1", FlowStage), ("stage 2", WriteStage))
    saved = {}
    for label, stage in stages:  # the classes' methods: prepare makes its own stage objects
        saved[label] = (stage.load, stage.run, stage.finish)
        stage.load = timed(f"{label} load", stage.load)
        stage.run = timed(f"{label} run", stage.run)
        stage.finish = timed(f"{label} finish", stage.finish)
    try:
        total, _ = pipeline_cpu(folder, cfg, flow, workers, 1, replay)
    finally:
        for label, stage in stages:
            stage.load, stage.run, stage.finish = saved[label]
    print(f"\nCPU ms per clip by stage part, {workers} worker(s), estimator replaced by a replay (thread clock)")
    for name, t in spent.items():
        print(f"  {name:<32}{1e3 * t / n_clips:>7.2f}")
    rest = total - sum(spent.values()) / n_clips
    print(f"  {'rest (main; 1w: + write-behind)':<32}{1e3 * rest:>7.2f}")
    print(f"  {'total o':<32}{1e3 * total:>7.2f}")
    main = rest + (spent.get("stage 1 run", 0) + spent.get("stage 2 run", 0)) / n_clips
    return total, main


def profile(folder: Path, cfg, flow: dict, n_clips: int) -> None:
    """cProfile (CPU clock) of a 1-worker prepare with the helper thread's work done in line."""
    from cogrobot.data import pool, prepare

    def inline(stage, tasks):
        for t in tasks:
            yield stage(t)

    saved = pool._ahead
    pool._ahead = inline
    out = Path(tempfile.mkdtemp(prefix="prof-prepare-"))
    prof = cProfile.Profile(time.process_time)
    try:
        one = cfg.model_copy(update={"workers": 1})
        prepare.prepare_dataset(folder, out, one, build_flow(flow), progress=False)  # warm
        shutil.rmtree(out)
        est = build_flow(flow)
        prof.enable()
        prepare.prepare_dataset(folder, out, one, est, progress=False)
        prof.disable()
    finally:
        pool._ahead = saved
        shutil.rmtree(out, ignore_errors=True)
    stats = pstats.Stats(prof).stats
    groups: dict[str, float] = {}
    rows = []
    for (file, line, func), (_, _, tottime, _, _) in stats.items():
        key = f"{file}:{line}({func})"
        stage = next((s for s, pats in STAGES.items() if any(p in key for p in pats)), "other")
        groups[stage] = groups.get(stage, 0.0) + tottime
        rows.append((tottime, key))
    total = sum(groups.values())
    print(f"\nprofile of a 1-worker run, ms CPU per clip ({n_clips} clips; cProfile adds a little to Python code)")
    for stage, t in sorted(groups.items(), key=lambda kv: -kv[1]):
        print(f"  {stage:<32}{1e3 * t / n_clips:>7.2f}")
    print(f"  {'total':<32}{1e3 * total / n_clips:>7.2f}")
    print("top functions (ms per clip):")
    for t, key in sorted(rows, reverse=True)[:25]:
        print(f"  {1e3 * t / n_clips:>7.3f}  {key[-110:]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--steps", type=int, default=155, help="steps per synthetic episode (bench_prepare's)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per measurement (the lowest CPU time counts)")
    ap.add_argument("--profile", action="store_true", help="also print a per-stage profile")
    args = ap.parse_args()
    from cogrobot.config.data import DataConfig

    cfg = DataConfig(size=args.size, val_fraction=0.0, min_motion=0.0)
    flow = {"type": "dis"}
    tmp = Path(tempfile.mkdtemp(prefix="prof-eps-"))
    try:
        make_episodes(tmp, args.episodes, args.steps, args.size * 2)
        d, n = bare_cpu(tmp, cfg, flow, args.repeat)
        one, one_wall = pipeline_cpu(tmp, cfg, flow, 1, args.repeat)
        two, two_wall = pipeline_cpu(tmp, cfg, flow, 2, args.repeat)
        print(f"dis {n} clips, ms CPU per clip: bare d {1e3 * d:.2f}  1w {1e3 * one:.2f} (o {1e3 * (one - d):.2f})  ")
        print(f"  2w {1e3 * two:.2f} (o {1e3 * (two - d):.2f});  wall ms per clip (load-dependent): ", end="")
        print(f"1w {1e3 * one_wall:.2f}  2w {1e3 * two_wall:.2f}")
        print(
            f"CPU-time ratios: 1w/bare = d/(d+o1) {d / one:.2f} (target >= 0.85);  "
            f"2w/1w on 2 idle cores <= 2 (d+o1)/(d+o2) {2 * one / two:.2f} (target >= 1.7)"
        )
        print(f"  2w/bare <= 2d/(d+o2) {2 * d / two:.2f} (both targets need >= 0.85 x 1.7 = 1.445)")
        o1, _ = pipeline_cpu(tmp, cfg, flow, 1, args.repeat, REPLAY)
        o2, _ = pipeline_cpu(tmp, cfg, flow, 2, args.repeat, REPLAY)
        print(f"o measured directly (estimator replaced by a replay of one flow): 1w {1e3 * o1:.2f}  2w {1e3 * o2:.2f}")
        print(
            f"  predicted: 1w/bare >= d/(d+o1) {d / (d + o1):.2f}, 2w/bare <= 2d/(d+o2) {2 * d / (d + o2):.2f}, "
            f"2w/1w <= 2(d+o1)/(d+o2) {2 * (d + o1) / (d + o2):.2f}"
        )
        if args.profile:
            _, main1 = stage_times(tmp, cfg, flow, n, 1, REPLAY)
            stage_times(tmp, cfg, flow, n, 2, REPLAY)
            de = one - o1  # the estimator's CPU time inside prepare (DIS converts each frame to grey once there)
            print(
                f"\nidle 2-core prediction: estimator in prepare {1e3 * de:.2f} ms/clip; 1 worker's main thread "
                f"{1e3 * (de + main1):.2f} (the helper's work beside it) -> 1w/bare ~ {d / (de + main1):.2f}; "
                f"2w/bare ~ {2 * d / (de + o2):.2f}; 2w/1w ~ {2 * (de + main1) / (de + o2):.2f} "
                "(upper bounds: no start-up, no imbalance)"
            )
            profile(tmp, cfg, flow, n)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
