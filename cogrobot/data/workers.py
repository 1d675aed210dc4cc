"""The per-episode work of ``prepare_dataset``, run by ``workers`` threads of this process.

- :data:`flow_task` (stage 1): hash the episode file (unless prepare already did), read the frames
  the clips use from one camera and resize them; estimate f_{0->i}; keep each clip's flow as the
  two things its flow video is made of (magnitude and colour-wheel index, :func:`flow_polar`),
  measure motion, sample magnitudes; save the episode's shard atomically.
- :data:`write_task` (stage 2): copy the kept clips' frames and encode their flow videos into the
  split arrays (positioned writes into preallocated files); digest what was written.

Each is a :class:`Stage`: ``load`` (read), ``run`` (compute and write), ``finish`` (hash). Each
worker is a thread with its own estimator; the process uses one torch and one OpenCV thread, and
everything heavy (the estimator, inflating, resizing, numpy, hashing, file I/O) runs without the
GIL, so ``n`` threads keep ``n`` cores busy with no process start-up, no copy-on-write and no
inter-process traffic. With one worker a helper thread does ``load`` of the next episode and
``finish`` of the last beside ``run`` of this one.
"""

from __future__ import annotations

import gc
import hashlib
import json
import mmap as _mmap
import os
import shutil
import threading
from collections import deque
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor, as_completed, wait
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cogrobot.core.errors import DataError
from cogrobot.data.clips import check_length, clip_indices, clip_starts, clip_steps, motion_of, resize_frames
from cogrobot.data.episodes import read_frames
from cogrobot.data.store import hash_files, xxh3_128

#: Digest of the big per-episode data (shard frames, flow-video rows): XXH3-128 (see
#: :func:`~cogrobot.data.store.xxh3_128`), ~30 GB/s; sha1, the fastest in hashlib, did ~1.6.
ROW_HASH = xxh3_128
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


def check_estimator(spec: dict) -> None:
    """Build the estimator once here (on the CPU) to surface config errors (e.g. missing weights) in one line."""
    from cogrobot.registry import get_registry

    params = dict(spec)
    name = params.pop("type")
    if "device" in params:
        params["device"] = "cpu"
    get_registry().build("flow", name, params)


def _estimator():
    """This thread's estimator, built on first use (a run that only reuses shards builds none)."""
    flows = _WORKER["flows"]
    key = threading.get_ident()
    if key not in flows:
        from cogrobot.registry import get_registry

        spec = dict(_WORKER["spec"])
        flows[key] = get_registry().build("flow", spec.pop("type"), spec)
    return flows[key]


def shard_done(shard: str | Path) -> bool:
    """A shard folder is complete once its ``meta.json`` exists (the folder appears by one rename)."""
    return (Path(shard) / "meta.json").is_file()


def shard_key(input_hash: str, key: dict) -> str:
    """The shard folder name of an episode: its file's hash and every parameter that affects the shard."""
    text = json.dumps({**key, "input": input_hash}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


#: How episode files are hashed (name and bytes) for shard names and the manifest's ``inputs``
#: (``inputs_algo``; manifests written with sha1 or, without ``inputs_algo``, sha256 are compared so).
INPUT_HASH = "xxh3_128"


def input_hash(path: str | Path, algo: str = INPUT_HASH) -> str:
    """The hash of an episode file (its name and bytes); a one-line DataError when it cannot be read."""
    try:
        return hash_files([path], algo)
    except OSError as exc:
        raise DataError(f"{path}: cannot read episode file: {exc}") from None


def _npy_header(fh, shape: tuple, dtype) -> None:
    np.lib.format.write_array_header_1_0(fh, {"descr": np.dtype(dtype).str, "fortran_order": False, "shape": shape})


def _write_npy(path: Path, array: np.ndarray) -> None:
    with open(path, "wb") as fh:
        _npy_header(fh, array.shape, array.dtype)
        fh.write(np.ascontiguousarray(array).data)


def _npy_data_offset(fh) -> int:
    """Where the data of a version-1 ``.npy`` file we wrote starts (its shape and dtype we know already)."""
    head = fh.read(10)
    if head[:8] != b"\x93NUMPY\x01\x00":
        raise DataError(f"{fh.name}: not a shard array of this version; delete the work folder and prepare again")
    return 10 + int.from_bytes(head[8:10], "little")


def _read_npy(path: Path, dtype, shape: tuple, mmap: bool = False) -> np.ndarray:
    """A shard array (written by this module) without parsing its header: its dtype and shape come from meta.

    ``mmap``: a plain read-only array over a memory map of the file (slices are plain views, not
    ``np.memmap`` objects).
    """
    count = int(np.prod(shape))
    with open(path, "rb") as fh:
        offset = _npy_data_offset(fh)
        if mmap:
            if not count:
                return np.zeros(shape, dtype)
            buf = _mmap.mmap(fh.fileno(), 0, access=_mmap.ACCESS_READ)
            return np.frombuffer(buf, dtype=dtype, count=count, offset=offset).reshape(shape)
        fh.seek(offset)
        return np.fromfile(fh, dtype=dtype, count=count).reshape(shape)


def read_meta(shard: str | Path) -> dict:
    """A shard's ``meta.json``: steps, starts, motion, clip_max, instruction, frames_digest, shapes."""
    with open(Path(shard) / "meta.json") as fh:
        return json.load(fh)


def read_samples(shard: str | Path, meta: dict) -> np.ndarray:
    """(N, k) uint16 flow-magnitude samples of a shard's clips in 1/MAG_SCALE px (for the dataset percentile)."""
    return _read_npy(Path(shard) / "samples.npy", np.uint16, tuple(meta["samples_shape"]))


class Stage:
    """A per-episode task in three parts; calling it runs ``finish(task, run(task, load(task)))``.

    ``load(task)`` reads (I/O and decompression), ``run(task, loaded)`` computes and writes,
    ``finish(task, result)`` completes the result (hashing); ``load`` and ``finish`` must not touch
    the estimator, so that they can run in a thread beside ``run``. A ``pipelined`` stage's ``run``
    also takes a one-thread executor (or None) to which it hands each clip's bookkeeping (statistics
    and shard writes), in clip order, so that it runs beside the estimator.
    """

    def __init__(self, load, run, finish, pipelined: bool = False):
        self.load, self.run, self.finish = load, run, finish
        self.pipelined = pipelined  # run(task, loaded, post) can hand per-clip work to a ``post`` executor

    def __call__(self, task: dict) -> dict:
        return self.finish(task, self.run(task, self.load(task)))


def _load_episode(task: dict):
    """Stage 1 read: the resized frames of the steps some clip uses (and their digest), or a finished result."""
    inp = task.get("input") or input_hash(task["path"], task.get("input_algo", INPUT_HASH))
    shard = Path(task["work"]) / shard_key(inp, task["key"])
    done = {"name": task["name"], "input": inp, "shard": str(shard)}
    if shard_done(shard):
        meta = read_meta(shard)
        return {**done, "reused": True, **_kept(task, meta, lambda: read_samples(shard, meta))}
    cfg = task["data"]
    f, interval = cfg["num_frames"], cfg["interval"]

    def wanted(length: int) -> np.ndarray:
        check_length(length, (f - 1) * interval + 1, task["path"])
        return clip_steps(clip_starts(length, f, interval, task["stride"]), f, interval)

    try:
        frames, ep = read_frames(task["path"], cfg["camera"], wanted)  # one camera, the clips' steps only
    except DataError as exc:
        return {"name": task["name"], "input": inp, "error": str(exc)}
    frames = resize_frames(frames, cfg["size"])
    return done, frames, wanted(len(ep)), ep, ROW_HASH(frames).hexdigest()


#: Shards keep |flow| as uint16 in 1/MAG_SCALE px (up to 1023.98 px).
MAG_SCALE = 64
#: Clips whose rows may wait for a pipelined stage's ``post`` thread (bounds memory to a few clips).
_IN_FLIGHT = 2


def _compute_flow(task: dict, loaded, post=None) -> dict:
    """Stage 1 work -> {'name', 'input', 'shard', 'reused', 'clips'}.

    The shard is a folder: ``frames.npy`` (K, S, S, 3) uint8, the resized frames of the K steps some
    clip uses (read and resized once per episode, however many clips share them); ``mag.npy``
    (N, F - 1, S, S) uint16 |f_{0->i}| in 1/MAG_SCALE px and ``wheel.npy`` (N, F - 1, S, S) uint16, the
    colour-wheel index of its direction (see :func:`~cogrobot.data.flowviz.flow_polar`): all a flow
    video needs besides the normaliser, streamed clip by clip so a long episode never sits in
    memory; ``samples.npy`` (N, k) uint16 magnitudes of every k-th pixel (for the dataset percentile);
    ``meta.json`` with the steps, clip starts, motion, per-clip maximum, instruction and the frames'
    digest. It is built in a temp folder and renamed into place.
    """
    from cogrobot.data.flowviz import flow_polar

    if isinstance(loaded, dict):
        return loaded
    done, frames, steps, ep, frames_digest = loaded
    shard, cfg = Path(done["shard"]), task["data"]
    f, s, interval = cfg["num_frames"], cfg["size"], cfg["interval"]
    starts = clip_starts(len(ep), f, interval, task["stride"])
    tmp = shard.with_name(f".{shard.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    _write_npy(tmp / "frames.npy", frames)
    motion, clip_max, samples = [], [], []
    shape = (len(starts), f - 1, s, s)
    clips = (np.searchsorted(steps, clip_indices(start, f, interval)) for start in starts)

    def after(mag: np.ndarray, wheel: np.ndarray) -> None:  # one clip's statistics and shard rows, in clip order
        reach = mag.reshape(f - 1, -1).max(0)  # the largest |f_{0->i}| each pixel reaches
        motion.append(motion_of(reach=reach))
        clip_max.append(float(reach.max()))
        mag *= MAG_SCALE
        if clip_max[-1] * MAG_SCALE > 65535:
            np.minimum(mag, 65535, out=mag)
        codes = np.rint(mag, out=mag).astype(np.uint16)
        samples.append(codes.reshape(-1)[:: max(1, codes.size // 4096)].copy())  # every k-th pixel
        fm.write(codes.data)
        fw.write(wheel.data)

    pending: deque = deque()  # at most _IN_FLIGHT clips wait for ``post`` (one thread: clip order kept)
    with open(tmp / "mag.npy", "wb") as fm, open(tmp / "wheel.npy", "wb") as fw:
        _npy_header(fm, shape, np.uint16)
        _npy_header(fw, shape, np.uint16)
        try:
            for flow in _estimator().clips_from_first(frames, clips):
                mag, wheel = flow_polar(flow)  # (F - 1, S, S) each
                if post is None:
                    after(mag, wheel)
                    continue
                pending.append(post.submit(after, mag, wheel))
                if len(pending) > _IN_FLIGHT:
                    pending.popleft().result()
            while pending:
                pending.popleft().result()
        except BaseException:
            wait(pending)  # nothing may still write to the files once they close; the first error is the one raised
            raise
    samples = np.stack(samples)
    _write_npy(tmp / "samples.npy", samples)
    meta = {
        "steps": np.asarray(steps).tolist(),
        "starts": list(starts),
        "motion": np.asarray(motion, np.float32).tolist(),
        "clip_max": np.asarray(clip_max, np.float32).tolist(),
        "instruction": ep.instruction,
        "frames_digest": frames_digest,
        "frames_shape": list(frames.shape),
        "flow_shape": list(shape),
        "samples_shape": list(samples.shape),
    }
    with open(tmp / "meta.json", "w") as fh:
        fh.write(json.dumps(meta))  # dumps: the C encoder in one go (dump encodes in Python, piece by piece)
    try:
        os.replace(tmp, shard)
    except OSError:  # another run finished the same shard first: keep theirs
        shutil.rmtree(tmp, ignore_errors=True)
    return {**done, "reused": False, "clips": len(starts), **_kept(task, meta, lambda: samples)}


def _kept(task: dict, meta: dict, samples) -> dict:
    """What the main process needs of a shard between the stages: its meta, which clips pass the
    low-motion filter (``keep``, the one place the filter is applied) and, for a train episode, the
    histogram of those clips' magnitude samples (the dataset normaliser is a percentile of their
    sum). ``samples()`` gives the (N, k) uint16 samples."""
    keep = np.asarray(meta["motion"], np.float32) >= task["min_motion"]
    counts = np.bincount(samples()[keep].ravel()) if task["train"] and keep.any() else np.zeros(0, np.int64)
    return {"meta": meta, "keep": keep, "counts": counts}


def _as_is(task: dict, result: dict) -> dict:
    return result


#: Stage 1 for one episode -> {'name', 'input', 'shard', ...} or {'name', 'input', 'error'}.
flow_task = Stage(_load_episode, _compute_flow, _as_is, pipelined=True)

#: The split arrays stage 2 fills row by row (the rest are small, written by the main process).
ROW_ARRAYS = ("frames", "flow_video", "first_frame")


def _pwrite(fd: int, array: np.ndarray, offset: int) -> None:
    view = memoryview(np.ascontiguousarray(array)).cast("B")
    while view:
        n = os.pwrite(fd, view, offset)
        view, offset = view[n:], offset + n


def _iov_max() -> int:
    """Buffers per ``os.pwritev`` call: the system's limit (1024 on Linux and macOS), at most 1024; 16 if unknown."""
    try:
        n = os.sysconf("SC_IOV_MAX")
    except (AttributeError, ValueError, OSError):
        n = -1
    return min(n, 1024) if n > 0 else 16


_IOV_MAX = _iov_max()


def _pwritev(fd: int, views: list, offset: int) -> None:
    """Write ``views`` one after another at ``offset`` with no gather copy (``pwritev``; plain writes elsewhere)."""
    if not hasattr(os, "pwritev"):
        for v in views:
            _pwrite(fd, np.frombuffer(v, np.uint8), offset)
            offset += len(v)
        return
    total = sum(len(v) for v in views)
    n = os.pwritev(fd, views, offset)
    if n < total:  # a short write (rare; e.g. a signal): finish the rest plainly
        _pwrite(fd, np.frombuffer(b"".join(views), np.uint8)[n:], offset + n)


def _copy_frames(task: dict):
    """Stage 2 read: write the kept clips' frames and first frames (copies of the shard's frames); open the flow.

    ``task``: folder, shard, offset, data offsets of the split files, the shard's meta (steps, kept
    starts, frames digest and shapes), the kept clips' indices and scales, num_frames, interval, gamma.
    """
    folder, shard, off, meta = Path(task["folder"]), Path(task["shard"]), task["offset"], task["meta"]
    f, interval = task["num_frames"], task["interval"]
    frames = _read_npy(shard / "frames.npy", np.uint8, tuple(meta["frames_shape"]))
    starts = np.asarray(meta["starts"], np.int64)[task["keep"]]
    rows = np.searchsorted(np.asarray(meta["steps"]), starts[:, None] + interval * np.arange(f))  # (n, F)
    clip_bytes, first_bytes = f * frames[0].nbytes, frames[0].nbytes
    fds = {n: os.open(folder / f"{n}.npy", os.O_WRONLY) for n in ("frames", "first_frame")}
    views = [memoryview(frame).cast("B") for frame in frames]  # each frame's bytes, written where clips need it
    per_call = max(1, _IOV_MAX // f)  # clips per pwritev call
    try:
        for lo in range(0, len(rows), per_call):
            block = rows[lo : lo + per_call]
            _pwritev(
                fds["frames"],
                [views[r] for r in block.ravel()],
                task["data_offset"]["frames"] + (off + lo) * clip_bytes,
            )
            _pwritev(
                fds["first_frame"],
                [views[r] for r in block[:, 0]],
                task["data_offset"]["first_frame"] + (off + lo) * first_bytes,
            )
    finally:
        for fd in fds.values():
            os.close(fd)
    # frames and first_frame are exact copies of the shard's frames at these indices: digest those
    h = ROW_HASH(f"{meta['frames_digest']}:{frames.shape}:{f}".encode())
    h.update(np.ascontiguousarray(rows, np.int32).data)
    flow_shape = tuple(meta["flow_shape"])
    return {
        "mag": _read_npy(shard / "mag.npy", np.uint16, flow_shape, mmap=True),
        "wheel": _read_npy(shard / "wheel.npy", np.uint16, flow_shape, mmap=True),
        "frames_digest": h.hexdigest(),
    }


def _write_rows(task: dict, loaded: dict) -> dict:
    """Stage 2 work: encode the kept clips' flow videos into rows [offset, offset + n) of the split."""
    from cogrobot.data.flowviz import encode_polar_video

    path = Path(task["folder"]) / "flow_video.npy"
    mag, wheel = loaded["mag"], loaded["wheel"]
    _, fm1, s, _ = mag.shape
    video = np.empty((fm1 + 1, s, s, 3), np.uint8)
    start = task["data_offset"]["flow_video"] + task["offset"] * video.nbytes
    fd = os.open(path, os.O_WRONLY)
    try:
        for row, (j, scale) in enumerate(zip(task["keep"], task["scales"])):
            encode_polar_video(mag[j], wheel[j], scale, task["gamma"], out=video, unit=1.0 / MAG_SCALE)
            _pwrite(fd, video, start + row * video.nbytes)
    finally:
        os.close(fd)
    rows = (str(path), start, len(task["keep"]) * video.nbytes)
    return {"digests": {"frames": loaded["frames_digest"]}, "rows": rows}


def _digest_rows(task: dict, result: dict) -> dict:
    """Stage 2 finish: digest of the flow-video rows just written (prepare combines digests into the content hash)."""
    path, start, size = result.pop("rows")
    h = ROW_HASH()
    with open(path, "rb") as fh:
        fh.seek(start)
        while size > 0:
            block = fh.read(min(size, 1 << 22))
            if not block:
                raise DataError(f"{path}: short read while hashing rows")
            h.update(block)
            size -= len(block)
    result["digests"]["flow_video"] = h.hexdigest()
    return result


#: Stage 2 for one episode -> {'digests'}.
write_task = Stage(_copy_frames, _write_rows, _digest_rows)


def allocate(path: Path, shape: tuple) -> int:
    """Create an all-zero uint8 ``.npy`` of ``shape`` for the workers to fill by positioned writes (a sparse file).

    Returns where its data starts.
    """
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, {"descr": "|u1", "fortran_order": False, "shape": tuple(shape)})
        start = fh.tell()
        fh.truncate(start + int(np.prod(shape)))
    return start


def _ahead(stage: Stage, tasks: list):
    """``map(stage, tasks)`` in this thread, with ``load`` of the next task and ``finish`` of the last in a helper.

    A pipelined stage also gets a second helper for its per-clip bookkeeping (its threads start on first use).
    """
    if not tasks:
        return
    with ThreadPoolExecutor(1) as helper, ThreadPoolExecutor(1) as post:
        loaded = helper.submit(stage.load, tasks[0])
        finished = None
        for i, task in enumerate(tasks):
            current = loaded.result()
            if i + 1 < len(tasks):
                loaded = helper.submit(stage.load, tasks[i + 1])
            result = stage.run(task, current, post) if stage.pipelined else stage.run(task, current)
            if finished is not None:
                yield finished.result()
            finished = helper.submit(stage.finish, task, result)
        yield finished.result()


def _init_process(flow_spec: dict) -> None:
    import cv2
    import torch

    gc.freeze()  # a forked worker: what it inherited (torch and all) is never garbage; keep the collector off it
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    _WORKER.update(spec=flow_spec, flows={})


class Workers:
    """``map`` over ``n`` workers: threads of this process, or with ``processes`` a fork pool of ``n`` processes.

    One worker runs in this thread with a read-ahead helper. Threads cost nothing to start and share
    memory, but only scale when the estimator runs without the GIL (``FlowEstimator.gil_free``).
    """

    def __init__(self, n: int, flow_spec: dict, processes: bool = False):
        self.n, self.spec, self.pool = n, flow_spec, None
        self.processes = processes and n > 1

    def __enter__(self):
        self._threads = one_thread()
        self._threads.__enter__()
        gc.freeze()  # the collector skips this process's existing objects while we work (undone in __exit__)
        _WORKER.update(spec=self.spec, flows={})
        if self.processes:
            from multiprocessing import get_context

            self.pool = ProcessPoolExecutor(
                self.n, mp_context=get_context("fork"), initializer=_init_process, initargs=(self.spec,)
            )
        return self

    def __exit__(self, *exc):
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
        _WORKER.pop("flows", None)
        gc.unfreeze()
        self._threads.__exit__(*exc)

    def map(self, stage: Stage, tasks, desc: str, progress: bool, on_result=None) -> list:
        """``[stage(t) for t in tasks]``; ``on_result(result, bar)`` sees each result as it comes."""
        tasks = list(tasks)
        bar = tqdm(total=len(tasks), unit="episode", desc=desc, disable=not progress, dynamic_ncols=True)
        try:
            if self.n == 1:
                results = []
                for res in _ahead(stage, tasks):
                    results.append(res)
                    if on_result:
                        on_result(res, bar)
                    bar.update()
                return results
            results = [None] * len(tasks)
            threads = None if self.pool else ThreadPoolExecutor(self.n, thread_name_prefix="prepare")
            pool = self.pool or threads
            try:
                futures = {pool.submit(stage, t): i for i, t in enumerate(tasks)}
                try:
                    for fut in as_completed(futures):
                        res = results[futures[fut]] = fut.result()
                        if on_result:
                            on_result(res, bar)
                        bar.update()
                except BaseException:
                    for fut in futures:
                        fut.cancel()
                    raise
            finally:
                if threads is not None:
                    threads.shutdown(wait=True)
            return results
        finally:
            bar.close()
