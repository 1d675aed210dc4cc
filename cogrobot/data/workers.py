"""The per-episode work of ``prepare_dataset``, run in worker processes (or in-process for one worker).

- :data:`flow_task` (stage 1): read the frames the clips use from one camera, resize them, estimate
  f_{0->i}, measure motion, sample magnitudes; save the episode's shard atomically.
- :data:`write_task` (stage 2): encode the kept clips' flow videos and write the episode's rows
  straight into the split arrays through memory maps; digest the rows for the content hash.

Each is a :class:`Stage`: ``load`` (read), ``run`` (compute and write), ``finish`` (hash). Each worker
uses one torch and one OpenCV thread: one worker per core. A pool worker runs the three in turn; with
one worker, in this process, a helper thread reads the next episode and hashes the last one's rows
while the estimator works on this one (reading, inflating and hashing release the GIL).
"""

from __future__ import annotations

import gc
import hashlib
import os
import shutil
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from contextlib import contextmanager
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cogrobot.core.errors import DataError
from cogrobot.data.clips import (
    check_length,
    clip_indices,
    clip_starts,
    clip_steps,
    flow_magnitude,
    motion_of,
    resize_frames,
)
from cogrobot.data.episodes import read_frames

#: Shards keep flow as int16 in 1/32 px (range +-1023 px): exact enough, and fast to convert.
FLOW_SCALE = 32
_WORKER: dict = {}


@contextmanager
def one_thread():
    """Run the block with one torch and one OpenCV thread, then restore the caller's settings.

    Small tensor ops on a busy CPU are many times slower with several threads than with one.
    """
    import cv2
    import torch

    saved = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        torch.set_num_threads(saved[0])
        cv2.setNumThreads(saved[1])


def _init_worker(flow_spec: dict, freeze: bool = True) -> None:
    import cv2
    import torch

    if freeze:  # a forked worker: what it inherited (torch and all) is never garbage; keep the collector off it
        gc.freeze()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    _WORKER["spec"] = flow_spec
    _WORKER.pop("flow", None)


def check_estimator(spec: dict) -> None:
    """Build the estimator once here (on the CPU, so no CUDA state reaches forked workers) to surface config errors."""
    from cogrobot.registry import get_registry

    params = dict(spec)
    name = params.pop("type")
    if "device" in params:
        params["device"] = "cpu"
    get_registry().build("flow", name, params)


def _estimator():
    if "flow" not in _WORKER:  # built on first use, so a run that only reuses shards builds nothing
        from cogrobot.registry import get_registry

        spec = dict(_WORKER["spec"])
        _WORKER["flow"] = get_registry().build("flow", spec.pop("type"), spec)
    return _WORKER["flow"]


def shard_done(shard: str | Path) -> bool:
    """A shard folder is complete once its ``meta.npz`` exists (the folder appears by one rename)."""
    return (Path(shard) / "meta.npz").is_file()


def _write_npy(path: Path, shape: tuple, dtype, blocks) -> None:
    """Stream ``blocks`` (arrays whose bytes fill ``shape`` in order) into a ``.npy`` file, without a memory map."""
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, {"descr": np.dtype(dtype).str, "fortran_order": False, "shape": shape})
        for block in blocks:
            fh.write(np.ascontiguousarray(block, dtype=dtype).data)


class Stage:
    """A per-episode task in three parts; calling it runs ``finish(task, run(task, load(task)))``.

    ``load(task)`` reads (I/O and decompression), ``run(task, loaded)`` computes and writes,
    ``finish(task, result)`` completes the result (hashing); ``load`` and ``finish`` must not touch
    the estimator, so that they can run in a thread beside ``run``.
    """

    def __init__(self, load, run, finish):
        self.load, self.run, self.finish = load, run, finish

    def __call__(self, task: dict) -> dict:
        return self.finish(task, self.run(task, self.load(task)))


def _load_episode(task: dict):
    """Stage 1 read: the resized frames of the steps some clip uses, or a result when there is nothing to compute."""
    shard = Path(task["shard"])
    if shard_done(shard):
        return {"name": task["name"], "shard": str(shard), "reused": True}
    cfg = task["data"]
    f, interval = cfg["num_frames"], cfg["interval"]

    def wanted(length: int) -> np.ndarray:
        check_length(length, (f - 1) * interval + 1, task["path"])
        return clip_steps(clip_starts(length, f, interval, task["stride"]), f, interval)

    try:
        frames, ep = read_frames(task["path"], cfg["camera"], wanted)  # one camera, the clips' steps only
    except DataError as exc:
        return {"name": task["name"], "error": str(exc)}
    return resize_frames(frames, cfg["size"]), wanted(len(ep)), ep


def _compute_flow(task: dict, loaded) -> dict:
    """Stage 1 work -> {'name', 'shard', 'reused', 'clips'}.

    The shard is a folder: ``frames.npy`` (K, S, S, 3) uint8, the resized frames of the K steps some
    clip uses (read and resized once per episode, however many clips share them); ``flow.npy``
    (N, F - 1, S, S, 2) int16 in 1/FLOW_SCALE px, streamed clip by clip so a long episode never sits
    in memory; ``meta.npz`` with those steps, clip starts, motion, per-clip maximum, magnitude
    samples and the instruction. It is built in a temp folder and renamed into place.
    """
    if isinstance(loaded, dict):
        return loaded
    frames, steps, ep = loaded
    shard, cfg = Path(task["shard"]), task["data"]
    f, s, interval = cfg["num_frames"], cfg["size"], cfg["interval"]
    starts = clip_starts(len(ep), f, interval, task["stride"])
    tmp = shard.with_name(f".{shard.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    np.save(tmp / "frames.npy", frames)
    motion, clip_max, samples = [], [], []

    def flows():
        for start in starts:
            flow = _estimator().from_first(frames[np.searchsorted(steps, clip_indices(start, f, interval))])
            mag = flow_magnitude(flow)  # (F - 1, S, S)
            motion.append(motion_of(magnitude=mag))
            clip_max.append(mag.max())
            samples.append(mag.ravel()[:: max(1, mag.size // 4096)])  # every k-th pixel, for the dataset percentile
            flow *= FLOW_SCALE  # in place: the estimator's array is ours
            yield np.rint(flow, out=flow)

    _write_npy(tmp / "flow.npy", (len(starts), f - 1, s, s, 2), np.int16, flows())
    np.savez(
        tmp / "meta.npz",
        steps=np.asarray(steps, np.int32),
        starts=np.asarray(starts, np.int32),
        motion=np.asarray(motion, np.float32),
        clip_max=np.asarray(clip_max, np.float32),
        samples=np.stack(samples).astype(np.float32),
        instruction=np.asarray(ep.instruction),
    )
    try:
        os.replace(tmp, shard)
    except OSError:  # another run finished the same shard first: keep theirs
        shutil.rmtree(tmp, ignore_errors=True)
    return {"name": task["name"], "shard": str(shard), "reused": False, "clips": len(starts)}


def _nothing(task: dict) -> None:
    return None


def _as_is(task: dict, result: dict) -> dict:
    return result


#: Stage 1 for one episode -> {'name', 'shard', ...} or {'name', 'error'}.
flow_task = Stage(_load_episode, _compute_flow, _as_is)

#: The split arrays stage 2 fills row by row (the rest are small, written by the main process).
ROW_ARRAYS = ("frames", "flow_video", "first_frame")


def _write_rows(task: dict, _loaded=None) -> dict:
    """Stage 2 work: encode the kept clips' flow videos into rows [offset, offset + n) of a split."""
    from cogrobot.data.flowviz import encode_flow_video

    folder, shard, off = Path(task["folder"]), Path(task["shard"]), task["offset"]
    keep = np.flatnonzero(np.asarray(task["keep"]))
    with np.load(shard / "meta.npz") as z:
        steps, starts, clip_max = z["steps"], z["starts"], z["clip_max"]
    frames = np.load(shard / "frames.npy", mmap_mode="r")
    flow = np.load(shard / "flow.npy", mmap_mode="r")
    arrays = {n: np.load(folder / f"{n}.npy", mmap_mode="r+") for n in ROW_ARRAYS}
    scales = np.maximum(clip_max[keep], 1e-3) if task["mode"] == "clip" else np.full(len(keep), task["max_mag"])
    for row, (j, scale) in enumerate(zip(keep, scales), start=off):
        clip = frames[np.searchsorted(steps, clip_indices(int(starts[j]), task["num_frames"], task["interval"]))]
        arrays["frames"][row] = clip
        arrays["first_frame"][row] = clip[0]
        encode_flow_video(flow[j], float(scale), task["gamma"], out=arrays["flow_video"][row], unit=1.0 / FLOW_SCALE)
    rows = {n: a[off : off + len(keep)] for n, a in arrays.items()}
    return {"scales": scales.astype(np.float32).tolist(), "rows": rows}


def _digest_rows(task: dict, result: dict) -> dict:
    """Stage 2 finish: sha256 of the rows just written, per array (prepare combines them into the content hash)."""
    rows = result.pop("rows")
    result["digests"] = {n: hashlib.sha256(memoryview(a).cast("B")).hexdigest() for n, a in rows.items()}
    del rows  # the last views of the memory maps: unmapped, the pages reach the files
    return result


#: Stage 2 for one episode -> {'scales', 'digests'}.
write_task = Stage(_nothing, _write_rows, _digest_rows)


def allocate(path: Path, shape: tuple) -> None:
    """Create an all-zero uint8 ``.npy`` of ``shape`` for the workers to fill through memory maps (a sparse file)."""
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, {"descr": "|u1", "fortran_order": False, "shape": tuple(shape)})
        fh.truncate(fh.tell() + int(np.prod(shape)))


def _ahead(stage: Stage, tasks: list):
    """``map(stage, tasks)`` in this process, with ``load`` of the next task and ``finish`` of the last in a thread."""
    if not tasks:
        return
    with ThreadPoolExecutor(1) as helper:
        loaded = helper.submit(stage.load, tasks[0])
        finished = None
        for i, task in enumerate(tasks):
            current = loaded.result()
            if i + 1 < len(tasks):
                loaded = helper.submit(stage.load, tasks[i + 1])
            result = stage.run(task, current)
            if finished is not None:
                yield finished.result()
            finished = helper.submit(stage.finish, task, result)
        yield finished.result()


class Workers:
    """``map`` over a fork pool of ``n`` processes, or in this process (one thread) when ``n`` is 1."""

    def __init__(self, n: int, flow_spec: dict):
        self.n, self.spec, self.pool = n, flow_spec, None

    def __enter__(self):
        if self.n > 1:
            self.pool = ProcessPoolExecutor(
                self.n, mp_context=get_context("fork"), initializer=_init_worker, initargs=(self.spec,)
            )
        else:
            self._threads = one_thread()
            self._threads.__enter__()
            gc.freeze()  # the collector skips this process's existing objects while we work (undone in __exit__)
            _init_worker(self.spec, freeze=False)
        return self

    def __exit__(self, *exc):
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
        else:
            gc.unfreeze()
            self._threads.__exit__(*exc)

    def map(self, stage: Stage, tasks, desc: str, progress: bool, on_result=None):
        bar = tqdm(total=len(tasks), unit="episode", desc=desc, disable=not progress, dynamic_ncols=True)
        results = []
        for res in self.pool.map(stage, tasks) if self.pool else _ahead(stage, list(tasks)):
            results.append(res)
            if on_result:
                on_result(res, bar)
            bar.update()
        bar.close()
        return results
