"""Closed-loop evaluation in worker processes: ``cogrobot eval --workers N``.

Each worker is a process of its own that rebuilds the evaluation from an
:class:`~cogrobot.control.closed_loop.EvalSpec` (simulator name and params, the policy's path, the
planner spec: plain values) through a registry loaded like the caller's, and runs
:func:`~cogrobot.control.closed_loop.rollout` on one episode at a time with ``threads`` torch
threads. Episodes are handed out one by one to whichever worker is idle; results come back with
their index and :func:`~cogrobot.control.closed_loop.collect` puts them in protocol order, so the
summary is the serial one: an episode is a function of its env seed alone (tested), given the DiT's
compile mode, which the parent decides once for all of them (:meth:`EvalSpec.planned_compile`) and each
worker takes from the spec, not from the fork server's environment.

How workers start: from a fork server (multiprocessing's ``forkserver``), on purpose.
- Not ``fork`` of the caller: it may hold OpenGL state (robosuite keeps one EGL display per
  process, MuJoCo renderers their contexts, Mesa's llvmpipe rasterizer threads), torch's OpenMP
  pool and CUDA, none of which survive a fork. Every worker creates its own EGL context.
- Not plain ``spawn``: each worker would import torch and diffusers afresh, 5-15 s apiece on a
  busy 2-core machine (tests/test_closed_loop.py took 110 s that way, 20 s with the fork server).
- The fork server is a fresh process (started like ``spawn``) that imports :data:`PRELOAD` once
  (one thread, no GL, no OpenMP pool yet) and forks each worker from itself. Its environment is
  the caller's when it first started; the registry's plugin list and disabled names travel with each worker.
  Where there is no fork server (Windows), workers are spawned.

Failures: a worker that cannot build its components (bad policy, missing plugin) stops the
evaluation with its error. A worker that dies mid-episode (a segfault, the OOM killer) fails that
episode with the reason ``WorkerCrashed: ...`` and a replacement starts while episodes remain, at
most N replacements in all; past that, the remaining episodes fail with the same reason instead
of waiting for a worker that will not come. Ctrl-C (or any error here) terminates the workers.
"""

from __future__ import annotations

import os
import signal
import traceback
from collections import deque
from collections.abc import Iterator
from dataclasses import replace

from cogrobot.config.evaluation import ClosedLoopConfig
from cogrobot.control.closed_loop import EvalSpec, Rollout, episode_list, rollout, torch_threads

#: What the fork server imports once, so that each worker forked from it starts with them loaded
#: (not mujoco or robosuite: importing mujoco picks its GL backend from MUJOCO_GL, which the simulators set).
PRELOAD = ["cogrobot.control.parallel", "cogrobot.registry", "diffusers"]
#: How the reason of an episode whose worker crashed begins (not a function of its seed: a resume runs it again).
CRASHED = "WorkerCrashed"


def _context():
    """The fork server's multiprocessing context (with :data:`PRELOAD`), or spawn's where there is none."""
    from multiprocessing import get_all_start_methods, get_context

    if "forkserver" not in get_all_start_methods():
        return get_context("spawn")
    ctx = get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)  # no effect once this process's fork server runs
    return ctx


def start_server() -> None:
    """Start the fork server now, so that its imports overlap with the caller's own start-up (returns at once)."""
    if _context().get_start_method() == "forkserver":
        from multiprocessing import forkserver

        forkserver.ensure_running()


def registry_recipe(registry) -> tuple:
    """What rebuilds ``registry`` in another process: its built-in modules, entry points on/off, disabled names."""
    return tuple(registry.builtins), bool(registry.entry_points), tuple(sorted(registry.disabled))


def default_workers() -> int:
    """One worker per CPU this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class _RemoteTraceback(Exception):
    def __str__(self) -> str:
        return f'\n"""\n{self.args[0]}"""'


def _serve(spec: EvalSpec, cfg: ClosedLoopConfig, threads: int, recipe: tuple, conn) -> None:
    """A worker: build the components, then roll out each ``(index, seed, run, record)`` from ``conn`` until None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the parent stops us
    # llvmpipe rasterizes in this thread, not in one helper thread per core: a worker is one core's worth of work
    os.environ.setdefault("LP_NUM_THREADS", "0")
    from cogrobot import runtime
    from cogrobot.registry import Registry

    try:
        with torch_threads(threads):
            registry = Registry(builtins=recipe[0], entry_points=recipe[1], disabled=frozenset(recipe[2]))
            policy = spec.load_policy(registry)
            # evaluate_trained decided the mode for every plan; a direct caller's 'auto' is decided here from the
            # evaluation's plans, alike in every worker, never from the environment the fork server started with
            os.environ.pop(runtime.COMPILE_ENV, None)
            os.environ[runtime.COMPILE_ENV] = spec.planned_compile(cfg, policy)
            sim, make_controller, planner = spec.build(registry, policy)
            controller = make_controller()
    except BaseException as exc:  # noqa: BLE001 - every failure goes back to the parent, which raises it
        _send(conn, ("error", None, (exc, traceback.format_exc())))
        return
    try:
        conn.send(("ready", None, None))
        with torch_threads(threads):
            while True:
                try:
                    task = conn.recv()
                except EOFError:  # the parent is gone
                    return
                if task is None:
                    return
                index, seed, run, record = task
                conn.send(("done", index, rollout(sim, controller, planner, cfg, seed, run, record)))
    except (BrokenPipeError, ConnectionResetError):  # the parent stopped listening
        return
    finally:
        sim.close()


def _send(conn, message) -> None:
    try:
        conn.send(message)
    except (BrokenPipeError, ConnectionResetError):
        pass
    except Exception:  # noqa: BLE001 - an exception that does not pickle: send what it says
        exc, tb = message[2]
        conn.send(("error", None, (RuntimeError(f"{type(exc).__name__}: {exc}"), tb)))


def _how(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


def _crashed(task: tuple, cfg: ClosedLoopConfig, why: str) -> Rollout:
    _, seed, run, _ = task
    return Rollout(seed, run, cfg.first_env_seed + 1000 * seed + run, reason=f"{CRASHED}: {why}")


def run_episodes(
    spec: EvalSpec, cfg: ClosedLoopConfig, workers: int, registry, *, threads: int = 1, skip=frozenset()
) -> Iterator[tuple[int, Rollout]]:
    """``(episode index, rollout)`` of every episode of ``cfg`` but those indexed in ``skip`` (a resumed
    evaluation's), as they finish in ``workers`` processes.

    ``registry`` is rebuilt in each worker from :func:`registry_recipe`. Raises the first worker's
    start-up error; terminates the workers when the caller stops early, on Ctrl-C or on an error.
    """
    from multiprocessing.connection import wait

    from cogrobot import runtime

    if spec.compile == "auto":  # this process's --compile / COGROBOT_COMPILE, not the fork server's stale one
        spec = replace(spec, compile=runtime.compile_mode())
    ctx = _context()
    todo = deque((i, seed, run, i < cfg.animations) for i, (seed, run) in enumerate(episode_list(cfg)) if i not in skip)
    recipe = registry_recipe(registry)
    pool: dict = {}  # our end of each worker's pipe -> [process, the task it runs or None]
    replacements = workers

    def start() -> None:
        ours, theirs = ctx.Pipe()
        proc = ctx.Process(target=_serve, args=(spec, cfg, threads, recipe, theirs), daemon=True, name="cogrobot-eval")
        proc.start()
        theirs.close()  # so that our end reads EOF when the worker dies
        pool[ours] = [proc, None]

    def hand_out(conn) -> None:
        task = todo.popleft() if todo else None
        try:
            conn.send(task)  # None: no more episodes, the worker exits
        except OSError:  # it died just now: the task goes back, its EOF comes next
            if task is not None:
                todo.appendleft(task)
            task = None
        pool[conn][1] = task

    try:
        for _ in range(min(workers, len(todo))):
            start()
        while pool:
            for conn in wait(list(pool)):
                proc, task = pool[conn]
                try:
                    kind, index, payload = conn.recv()
                except (EOFError, OSError):  # the worker exited: done (exit code 0, no task) or died
                    proc.join(timeout=10)
                    del pool[conn]
                    conn.close()
                    if task is not None:
                        why = f"the worker process died ({_how(proc.exitcode)}) during this episode"
                        yield task[0], _crashed(task, cfg, why)
                    if proc.exitcode != 0 and todo and replacements > 0:
                        replacements -= 1
                        start()
                    if not pool:
                        why = f"no worker left ({workers} replacements used up, the last: {_how(proc.exitcode)})"
                        while todo:
                            left = todo.popleft()
                            yield left[0], _crashed(left, cfg, why)
                    continue
                if kind == "error":
                    exc, tb = payload
                    raise exc from _RemoteTraceback(tb)
                if kind == "done":
                    pool[conn][1] = None
                    yield index, payload
                hand_out(conn)
    finally:
        for conn, (proc, _) in pool.items():
            conn.close()
            if proc.is_alive():
                proc.terminate()
        for proc, _ in pool.values():
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
                proc.join()


__all__ = ["CRASHED", "PRELOAD", "default_workers", "registry_recipe", "run_episodes", "start_server"]
