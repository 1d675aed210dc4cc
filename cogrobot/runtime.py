"""How this process uses the CPU: the one place that decides torch's thread count, the OpenMP wait
policy and whether to compile, and that says what the CPU can do (AVX-512, native bf16, AMX).

On a machine whose cores another process holds, torch's default (one thread per core) collapses:
every parallel region waits for the thread that shares its core with the other process, and
OpenMP's spinning waits take CPU from the threads doing the work (3-10x slower than one thread
with a CPU hog on one of 2 cores, benchmarks/bench_generator.py --busy). The policy here:

- **OpenMP waits** (:func:`prepare_environment`, before torch loads): threads spin at most
  ``GOMP_SPINCOUNT=SPIN_COUNT`` iterations (libgomp's default is 300000, milliseconds of spinning
  per wait; ``KMP_BLOCKTIME`` for Intel's OpenMP likewise), then sleep: long enough to bridge the
  gaps between eager ops on an idle machine, short enough not to hold a contended core. A variable
  the user set is left alone.
- **Threads** (:func:`configure_threads`): an explicit count (``cogrobot --threads N``,
  ``COGROBOT_THREADS``, or ``OMP_NUM_THREADS``) is used as it is. Otherwise ("auto") the count is
  the cores this process may use (affinity, cgroup quota) less the cores other processes keep busy
  now (from ``/proc/stat``, our own CPU time subtracted), at least 1; :func:`rebalance`, cheap and
  rate-limited, re-decides it from the load since the last look, so a long training that meets a
  new neighbour drops to the free cores and comes back when they are free again.
- **Compile** (:func:`compile_mode`): ``auto`` / ``on`` / ``off`` from ``cogrobot --compile`` or
  ``COGROBOT_COMPILE``; the models decide what ``auto`` means for them (see cogrobot.models.dit). A job
  that knows how often it will plan (a closed-loop evaluation, a goal cache) decides once, before its
  first plan (:func:`planned_compile`, :func:`compiling`): compiled kernels round differently from
  eager ones, so a switch in the middle would make an episode's actions depend on when it ran.
- **bf16**: :func:`native_bf16` is true only when the CPU flags list AVX512-BF16 or AMX-BF16; a
  CPU without them emulates bf16 matmuls and gets slower, so nothing assumes it. :func:`bf16_autocast`
  (``COGROBOT_PRECISION`` auto / fp32 / bf16) says whether the DiT runs under CPU bf16 autocast.

:func:`describe` is what ``environment.json`` records. This module imports only the standard
library at import time (it must run before torch loads) and nothing of cogrobot above ``core``.
"""

from __future__ import annotations

import contextlib
import functools
import os
import platform
import resource
import time
from typing import Any

#: Spin iterations of an idle OpenMP thread before it sleeps (libgomp's default: 300000).
SPIN_COUNT = 10000
#: Seconds between two looks at the machine's load in :func:`rebalance`.
REBALANCE_EVERY_S = 5.0
#: Other processes' busy cores are rounded to whole cores with this margin: 0.4 busy cores
#: (a shell, a logger) still leave the core to us; 0.6 (a job that computes) take it.
BUSY_ROUNDING = 0.5

THREADS_ENV = "COGROBOT_THREADS"
OPENMP_VARS = ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")
COMPILE_ENV = "COGROBOT_COMPILE"
COMPILE_MODES = ("auto", "on", "off")
#: ``auto`` for a job of a known number of plans (:func:`planned_compile`): the DiT compiles from the first
#: plan of a job of at least this many, and never in a shorter one: about the 300 s of eager work after which
#: cogrobot.models.dit compiles under ``auto`` (about 1 s a plan of the default planner at one thread, docs/results.md).
COMPILE_AFTER_PLANS = 300
PRECISION_ENV = "COGROBOT_PRECISION"
PRECISIONS = ("auto", "fp32", "bf16")

#: CPU flags worth recording (the subset of /proc/cpuinfo that decides torch's fast paths).
FLAGS = ("avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")


# ---------------------------------------------------------------------------------------- the CPU
@functools.cache
def cpu_info() -> dict[str, Any]:
    """Model name, the flags of :data:`FLAGS` that the CPU has, and the cores this process may use."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name":
                    model = value.strip()
                elif key in ("flags", "Features"):
                    flags = set(value.split())
                    break
    except OSError:
        pass
    return {
        "model": model,
        "flags": [f for f in FLAGS if f in flags],
        "avx512": "avx512f" in flags,
        "avx512_bf16": "avx512_bf16" in flags,
        "amx": "amx_tile" in flags,
        "native_bf16": "avx512_bf16" in flags or "amx_bf16" in flags,
        "logical_cpus": os.cpu_count() or 1,
        "usable_cores": usable_cores(),
    }


def native_bf16() -> bool:
    """True when the CPU computes bf16 natively (AVX512-BF16 or AMX-BF16); never assumed."""
    return bool(cpu_info()["native_bf16"])


def usable_cores() -> int:
    """Cores this process may run on: its CPU affinity, capped by a cgroup v2 CPU quota."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    try:
        with open("/sys/fs/cgroup/cpu.max") as f:
            quota, period = f.read().split()[:2]
        if quota != "max":
            n = min(n, max(1, int(float(quota) / float(period))))
    except (OSError, ValueError):
        pass
    return max(1, n)


# ---------------------------------------------------------------------------------------- the load
def _cpu_jiffies() -> tuple[float, float] | None:
    """(busy, total) CPU seconds of the whole machine from /proc/stat, or None where there is none."""
    try:
        with open("/proc/stat") as f:
            fields = [float(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0.0)  # idle + iowait; steal counts as busy
    total = sum(fields[:8])
    return (total - idle) / hz, total / hz


def _own_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


class LoadProbe:
    """Cores other processes kept busy between two looks (``/proc/stat`` busy time less our own)."""

    def __init__(self):
        self.at, self.stat, self.own = time.monotonic(), _cpu_jiffies(), _own_cpu()

    def others_busy(self) -> float | None:
        """Busy cores of other processes since the last call (or construction); None without /proc/stat."""
        now, stat, own = time.monotonic(), _cpu_jiffies(), _own_cpu()
        prev, self.at, self.stat, self.own = (self.at, self.stat, self.own), now, stat, own
        if stat is None or prev[1] is None:
            return None
        wall = now - prev[0]
        machine_wall = stat[1] - prev[1][1]
        if wall <= 0 or machine_wall <= 0:
            return None
        cores = machine_wall / wall  # CPUs the machine has, as /proc/stat counts them
        busy = (stat[0] - prev[1][0]) / machine_wall * cores  # busy cores of the whole machine
        return max(0.0, busy - (own - prev[2]) / wall)


_boot: dict[str, LoadProbe | None] = {"probe": None}


def free_cores(min_interval: float = 0.1) -> tuple[int, float | None]:
    """(cores left to this process, other processes' busy cores) since :func:`prepare_environment`.

    The look spans the imports between that call and this one (our own CPU time is subtracted); when
    that was shorter than ``min_interval`` seconds, it waits for the rest.
    """
    probe = _boot["probe"] or LoadProbe()
    _boot["probe"] = None
    wait = min_interval - (time.monotonic() - probe.at)
    if wait > 0:
        time.sleep(wait)
    others = probe.others_busy()
    return _threads_for(others), others


def _threads_for(others: float | None) -> int:
    cores = usable_cores()
    if others is None:
        return cores
    return max(1, min(cores, cores - int(others + BUSY_ROUNDING)))


# ---------------------------------------------------------------------------------------- the policy
def prepare_environment(environ=None) -> dict[str, str]:
    """Bound OpenMP's spin-waiting (call before torch is imported); returns what it set.

    A value the user set (``OMP_WAIT_POLICY``, ``GOMP_SPINCOUNT``, ``KMP_BLOCKTIME``) is kept.
    """
    env = os.environ if environ is None else environ
    wanted = {}
    if "OMP_WAIT_POLICY" not in env and "GOMP_SPINCOUNT" not in env:
        wanted["GOMP_SPINCOUNT"] = str(SPIN_COUNT)
    if "OMP_WAIT_POLICY" not in env and "KMP_BLOCKTIME" not in env:
        wanted["KMP_BLOCKTIME"] = "1"  # ms; Intel's OpenMP default is 200
    env.update(wanted)
    _boot["probe"] = LoadProbe()
    return wanted


_state: dict[str, Any] = {"threads": None, "source": None, "others_busy": None, "probe": None, "next": 0.0}


def requested_threads(threads: int | None = None) -> tuple[int | None, str]:
    """An explicit thread count (argument, COGROBOT_THREADS, OMP_NUM_THREADS) and where it came from."""
    if threads:
        return int(threads), "--threads"
    for var in (THREADS_ENV, "OMP_NUM_THREADS"):
        value = os.environ.get(var, "").strip()
        if value:
            try:
                n = int(value)
            except ValueError:
                continue
            if n > 0:
                return n, var
    return None, "auto"


def configure_threads(threads: int | None = None) -> dict[str, Any]:
    """Set torch's intra-op threads by the policy above; returns what was chosen and why.

    ``threads`` (e.g. ``cogrobot --threads``) wins over the environment; without any, the cores
    other processes leave free (:func:`free_cores`).
    """
    import torch

    n, source = requested_threads(threads)
    others = None
    if n is None:
        n, others = free_cores()
    torch.set_num_threads(n)
    _state.update(threads=n, source=source, others_busy=others, probe=LoadProbe())
    _state["next"] = time.monotonic() + REBALANCE_EVERY_S
    return settings()


def rebalance() -> int | None:
    """Re-decide an "auto" thread count from the load since the last look (at most every few seconds).

    Call it from the main thread of a loop (torch's thread count is per calling thread); it costs a
    clock read between looks. Returns the new count when it changed, else None. Does nothing when the
    count was given explicitly or :func:`configure_threads` was never called.
    """
    if _state["source"] != "auto" or time.monotonic() < _state["next"]:
        return None
    _state["next"] = time.monotonic() + REBALANCE_EVERY_S
    others = _state["probe"].others_busy()
    n = _threads_for(others)
    _state["others_busy"] = others
    if n == _state["threads"]:
        return None
    import torch

    torch.set_num_threads(n)
    _state["threads"] = n
    return n


def snapshot() -> dict[str, Any]:
    """The policy state and torch's thread count, for :func:`restore` (a command run inside another program)."""
    import torch

    return {"torch_threads": torch.get_num_threads(), "state": dict(_state), "compile": os.environ.get(COMPILE_ENV)}


def restore(saved: dict[str, Any]) -> None:
    """Put back what :func:`snapshot` saw."""
    import torch

    torch.set_num_threads(saved["torch_threads"])
    _state.clear()
    _state.update(saved["state"])
    if saved["compile"] is None:
        os.environ.pop(COMPILE_ENV, None)
    else:
        os.environ[COMPILE_ENV] = saved["compile"]


def compile_mode(mode: str | None = None) -> str:
    """``auto``, ``on`` or ``off``: the argument, else ``COGROBOT_COMPILE``, else ``auto``."""
    value = (mode or os.environ.get(COMPILE_ENV) or "auto").strip().lower()
    if value in ("1", "true", "yes"):
        value = "on"
    if value in ("0", "false", "no"):
        value = "off"
    if value not in COMPILE_MODES:
        raise ValueError(f"compile mode {value!r}: expected one of {', '.join(COMPILE_MODES)}")
    return value


def planned_compile(plans: int, mode: str | None = None) -> str:
    """``on`` or ``off`` for a job that will run about ``plans`` plans: the mode given or set, and for ``auto``
    ``on`` from :data:`COMPILE_AFTER_PLANS` plans up. Decided once for the whole job, so that every plan runs
    the same kernels whatever the machine's speed, the order of the episodes or the workers."""
    value = compile_mode(mode)
    if value != "auto":
        return value
    return "on" if plans >= COMPILE_AFTER_PLANS else "off"


#: Why torch.compile failed in this process (then everything that would compile runs eagerly); None: no failure.
_COMPILE_FAILURE: dict[str, str | None] = {"why": None}


def note_compile_failure(why: str) -> None:
    """Record that torch.compile failed in this process (``why``: the exception's type and first line)."""
    _COMPILE_FAILURE["why"] = why


def compile_failure() -> str | None:
    """Why torch.compile failed in this process (the work then ran eagerly), or None: no failure so far."""
    return _COMPILE_FAILURE["why"]


@contextlib.contextmanager
def _environment(name: str, value: str):
    """Run the block with the environment variable ``name`` set to ``value``, then put back what was set."""
    saved = os.environ.get(name)
    os.environ[name] = value
    try:
        yield value
    finally:
        if saved is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = saved


def compiling(mode: str):
    """Run the block under compile mode ``mode`` (:data:`COMPILE_MODES`), then put back what was set."""
    return _environment(COMPILE_ENV, compile_mode(mode))


def bf16_autocast() -> bool:
    """Whether the DiT runs under CPU bf16 autocast: ``COGROBOT_PRECISION`` auto (the default) means only
    where the CPU has native bf16 (:func:`native_bf16`); ``fp32`` never; ``bf16`` always (emulated and
    slow without native support: for checks of its numerics)."""
    value = os.environ.get(PRECISION_ENV, "auto").strip().lower()
    if value not in PRECISIONS:
        raise ValueError(f"{PRECISION_ENV}={value!r}: expected one of {', '.join(PRECISIONS)}")
    return value == "bf16" or (value == "auto" and native_bf16())


def cpu_precision(value: str):
    """Run the block with ``COGROBOT_PRECISION`` set to ``value`` (:data:`PRECISIONS`), then put back what was
    set: a training whose config says ``train.precision: fp32`` keeps the DiT in float32 on a native-bf16 CPU."""
    if value not in PRECISIONS:
        raise ValueError(f"precision {value!r}: expected one of {', '.join(PRECISIONS)}")
    return _environment(PRECISION_ENV, value)


def settings() -> dict[str, Any]:
    """The thread policy in force: threads, where the count came from, the load seen, OpenMP variables."""
    threads = _state["threads"]
    if threads is None:
        try:
            import torch

            threads = torch.get_num_threads()
        except ImportError:
            threads = None
    return {
        "threads": threads,
        "threads_source": _state["source"] or "torch default",
        "others_busy_cores": None if _state["others_busy"] is None else round(_state["others_busy"], 2),
        "compile": os.environ.get(COMPILE_ENV, "auto"),
        "precision": os.environ.get(PRECISION_ENV, "auto"),
        "cpu_bf16_autocast": bf16_autocast() if os.environ.get(PRECISION_ENV, "auto") in PRECISIONS else None,
        "openmp": {k: os.environ[k] for k in OPENMP_VARS if k in os.environ},
    }


def describe() -> dict[str, Any]:
    """What ``environment.json`` records: the CPU (model, flags, native bf16) and the thread policy."""
    return {"cpu": cpu_info(), **settings()}
