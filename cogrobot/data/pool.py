"""Run a per-episode :class:`Stage` over ``n`` workers: threads of this process, or processes forked from it.

Threads cost nothing to start and share memory, but only scale when the work runs without the GIL
(``FlowEstimator.gil_free``: OpenCV's estimators, inflating, resizing, numpy, hashing, file I/O all
release it). Otherwise the workers are forked processes: they inherit the stage and what it holds
(an estimator is never pickled); only tasks and results travel, over one pipe per worker. With one
worker the stage runs in the calling thread and a helper thread does ``load`` of the next task and
``finish`` of the last beside it (:func:`_ahead`). Every worker uses one torch and one OpenCV thread.
"""

from __future__ import annotations

import gc
import sys
import traceback
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from contextlib import closing, contextmanager

from tqdm import tqdm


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


class Stage:
    """A per-episode task in three parts; calling it runs ``finish(task, run(task, load(task)))``.

    ``load(task)`` reads (I/O and decompression), ``run(task, loaded)`` computes and writes,
    ``finish(task, result)`` completes the result (hashing); ``load`` and ``finish`` must not touch
    the estimator, so that they can run in a thread beside ``run``. A ``pipelined`` stage's ``run``
    also takes a one-thread executor (or None) to which it hands each clip's bookkeeping (statistics
    and shard writes), in clip order, so that it runs beside the estimator. Tasks and results are
    plain picklable values (they cross process pipes); the stage itself never is pickled.
    """

    #: ``run(task, loaded, post)`` may hand per-clip work to a one-thread ``post`` executor.
    pipelined: bool = False

    def load(self, task: dict):
        raise NotImplementedError

    def run(self, task: dict, loaded, post=None) -> dict:
        raise NotImplementedError

    def finish(self, task: dict, result: dict) -> dict:
        return result

    def __call__(self, task: dict) -> dict:
        return self.finish(task, self.run(task, self.load(task)))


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


def _in_line(stage: Stage, tasks: list) -> Iterator[tuple[int, dict]]:
    """``(index, stage(task))`` in task order, in this thread with a read-ahead helper."""
    yield from enumerate(_ahead(stage, tasks))


def _threaded(stage: Stage, tasks: list, n: int) -> Iterator[tuple[int, dict]]:
    """``(index, stage(task))`` as each finishes, in ``n`` threads; on an error the tasks not started are dropped."""
    with ThreadPoolExecutor(n, thread_name_prefix="prepare") as pool:
        futures = {pool.submit(stage, t): i for i, t in enumerate(tasks)}
        try:
            for fut in as_completed(futures):
                yield futures[fut], fut.result()
        finally:
            for fut in futures:
                fut.cancel()


class _RemoteTraceback(Exception):
    """The traceback of an error in a worker process, as the ``__cause__`` of the error re-raised here."""

    def __str__(self) -> str:
        return f'\n"""\n{self.args[0]}"""'


def _serve(stage: Stage, pipe, inherited: list) -> None:
    """A forked worker: run the inherited ``stage`` on each task from ``pipe`` until the pipe closes.

    ``inherited``: the parent's ends of this and earlier workers' pipes, which the fork copied: closed
    here, so that each pipe closes when the parent closes its end.
    """
    import cv2
    import torch

    for other in inherited:
        other.close()
    gc.freeze()  # what it inherited (torch and all) is never garbage: keep the collector off it
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    while True:
        try:
            task = pipe.recv()
        except EOFError:
            return
        try:
            reply = (True, stage(task), None)
        except BaseException as exc:  # noqa: BLE001 - every failure goes back to the parent, which raises it
            reply = (False, exc, traceback.format_exc())
        try:
            pipe.send(reply)
        except OSError:  # the parent stopped listening (it met an error elsewhere)
            return
        except Exception:  # noqa: BLE001 - an error that does not pickle: send what it says
            pipe.send((False, RuntimeError(f"{type(reply[1]).__name__}: {reply[1]}"), reply[2]))


def _forked(stage: Stage, tasks: list, n: int) -> Iterator[tuple[int, dict]]:
    """``(index, stage(task))`` as each finishes, in ``n`` processes forked from this one that inherit ``stage``.

    On an error (or when the caller stops early) no new task starts; the running ones finish first.
    """
    from multiprocessing import get_context
    from multiprocessing.connection import wait

    ctx, todo = get_context("fork"), iter(enumerate(tasks))
    workers: dict = {}  # our end of each worker's pipe -> [process, index of its task or None]
    try:
        for _ in range(min(n, len(tasks))):
            ours, theirs = ctx.Pipe()
            proc = ctx.Process(target=_serve, args=(stage, theirs, [*workers, ours]), daemon=True, name="prepare")
            proc.start()
            theirs.close()
            workers[ours] = [proc, None]
        for pipe, w in workers.items():
            w[1] = _give(pipe, todo)
        while busy := {pipe: w for pipe, w in workers.items() if w[1] is not None}:
            ready = set(wait([*busy, *(w[0].sentinel for w in busy.values())]))
            for pipe, w in busy.items():
                if pipe not in ready and w[0].sentinel not in ready:
                    continue
                try:
                    ok, value, tb = pipe.recv()
                except EOFError:
                    raise BrokenProcessPool(
                        f"a worker process ended abruptly (exit code {w[0].exitcode}) on task {w[1]}"
                    ) from None
                if not ok:
                    value.__cause__ = _RemoteTraceback(tb)
                    raise value
                i, w[1] = w[1], _give(pipe, todo)
                yield i, value
    except KeyboardInterrupt:
        for proc, _ in workers.values():
            proc.terminate()
        raise
    finally:
        for pipe in workers:
            pipe.close()  # a worker ends at its next read or write of the pipe
        for proc, _ in workers.values():
            proc.join()


def _give(pipe, todo) -> int | None:
    """Send a worker its next task; its index, or None when there is none left."""
    i, task = next(todo, (None, None))
    if i is not None:
        pipe.send(task)
    return i


def _cuda_started() -> bool:
    """True once this process has started CUDA: a forked child can no longer use it."""
    torch = sys.modules.get("torch")
    return torch is not None and torch.cuda.is_initialized()


class Workers:
    """``map`` over ``n`` workers: threads of this process, or with ``processes`` ``n`` forked processes.

    One worker runs in this thread with a read-ahead helper. Processes are forked by each ``map``
    and inherit its stage. A process that has started CUDA (e.g. it built the estimator on a GPU)
    cannot fork workers that use it: there the workers are threads.
    """

    def __init__(self, n: int, processes: bool = False):
        self.n = n
        self.processes = processes and n > 1 and not _cuda_started()

    def __enter__(self):
        self._threads = one_thread()
        self._threads.__enter__()
        gc.freeze()  # the collector skips this process's existing objects while we work (undone in __exit__)
        return self

    def __exit__(self, *exc):
        gc.unfreeze()
        self._threads.__exit__(*exc)

    def map(self, stage: Stage, tasks, desc: str, progress: bool, on_result=None) -> list:
        """``[stage(t) for t in tasks]``; ``on_result(result, bar)`` sees each result as it comes."""
        tasks = list(tasks)
        results = [None] * len(tasks)
        if self.n == 1:
            done = _in_line(stage, tasks)
        else:
            done = (_forked if self.processes else _threaded)(stage, tasks, self.n)
        bar = tqdm(total=len(tasks), unit="episode", desc=desc, disable=not progress, dynamic_ncols=True)
        try:
            with closing(done) as finished:
                for i, res in finished:
                    results[i] = res
                    if on_result:
                        on_result(res, bar)
                    bar.update()
            return results
        finally:
            bar.close()
