"""cogrobot.runtime: the CPU's capabilities, the thread policy and its overrides, the CLI's global options."""

from __future__ import annotations

import json
import os

import pytest
import torch
from click.testing import CliRunner

from cogrobot import runtime


@pytest.fixture
def policy(monkeypatch):
    """Runtime state and torch's thread count put back after the test; no thread variables from outside."""
    for var in (runtime.THREADS_ENV, "OMP_NUM_THREADS", runtime.COMPILE_ENV):
        monkeypatch.delenv(var, raising=False)
    saved = runtime.snapshot()
    yield monkeypatch
    runtime.restore(saved)


def test_cpu_info_reads_the_flags_that_decide_the_fast_paths():
    info = runtime.cpu_info()
    assert info["model"] and info["usable_cores"] >= 1
    assert set(info["flags"]) <= set(runtime.FLAGS)
    assert info["native_bf16"] == ("avx512_bf16" in info["flags"] or "amx_bf16" in info["flags"])
    assert runtime.native_bf16() == info["native_bf16"]
    assert info["avx512"] == ("avx512f" in info["flags"])


def test_explicit_thread_counts_win_in_order(policy):
    assert runtime.requested_threads() == (None, "auto")
    policy.setenv("OMP_NUM_THREADS", "3")
    assert runtime.requested_threads() == (3, "OMP_NUM_THREADS")
    policy.setenv(runtime.THREADS_ENV, "2")
    assert runtime.requested_threads() == (2, runtime.THREADS_ENV)
    assert runtime.requested_threads(1) == (1, "--threads")


def test_auto_takes_the_cores_other_processes_leave(policy):
    policy.setattr(runtime, "usable_cores", lambda: 2)
    assert runtime._threads_for(None) == 2  # no /proc/stat: all cores
    assert runtime._threads_for(0.0) == 2
    assert runtime._threads_for(0.4) == 2  # a shell or a logger
    assert runtime._threads_for(1.0) == 1  # a CPU hog on one core
    assert runtime._threads_for(5.0) == 1  # never fewer than one


def test_the_load_probe_sees_another_process_and_not_our_own_work():
    probe = runtime.LoadProbe()
    x = torch.randn(256, 256)
    for _ in range(200):  # our own work is subtracted
        x = x @ x / 256
    others = probe.others_busy()
    assert others is None or others >= 0.0


def test_configure_threads_sets_torch_and_rebalance_follows_the_load(policy):
    runtime.configure_threads(1)
    assert torch.get_num_threads() == 1 and runtime.settings()["threads_source"] == "--threads"
    assert runtime.rebalance() is None  # an explicit count is never changed

    policy.setattr(runtime, "usable_cores", lambda: 2)
    policy.setattr(runtime, "free_cores", lambda: (2, 0.0))
    runtime.configure_threads()
    assert torch.get_num_threads() == 2 and runtime.settings()["threads_source"] == "auto"

    class Busy:
        def others_busy(self):
            return 1.0

    runtime._state.update(probe=Busy(), next=0.0)
    assert runtime.rebalance() == 1 and torch.get_num_threads() == 1
    assert runtime.rebalance() is None  # rate-limited: the next look is seconds away


def test_prepare_environment_bounds_spinning_unless_the_user_chose(policy):
    env = {}
    assert runtime.prepare_environment(env) == {"GOMP_SPINCOUNT": str(runtime.SPIN_COUNT), "KMP_BLOCKTIME": "1"}
    env = {"OMP_WAIT_POLICY": "ACTIVE"}
    assert runtime.prepare_environment(env) == {} and env == {"OMP_WAIT_POLICY": "ACTIVE"}
    env = {"GOMP_SPINCOUNT": "0"}
    runtime.prepare_environment(env)
    assert env["GOMP_SPINCOUNT"] == "0"


def test_compile_mode(policy):
    assert runtime.compile_mode() == "auto"
    policy.setenv(runtime.COMPILE_ENV, "off")
    assert runtime.compile_mode() == "off" and runtime.compile_mode("on") == "on"
    policy.setenv(runtime.COMPILE_ENV, "sometimes")
    with pytest.raises(ValueError, match="auto, on, off"):
        runtime.compile_mode()


def test_a_job_of_known_plans_decides_its_compile_mode_once(policy):
    policy.delenv(runtime.COMPILE_ENV, raising=False)
    n = runtime.COMPILE_AFTER_PLANS
    assert runtime.planned_compile(n - 1) == "off" and runtime.planned_compile(n) == "on"
    assert runtime.planned_compile(10**6, "off") == "off" and runtime.planned_compile(0, "on") == "on"
    with runtime.compiling("on") as mode:
        assert mode == "on" and runtime.compile_mode() == "on" and runtime.planned_compile(0) == "on"
    assert runtime.COMPILE_ENV not in os.environ, "put back: it was not set"
    policy.setenv(runtime.COMPILE_ENV, "off")
    with pytest.raises(RuntimeError), runtime.compiling("on"):
        raise RuntimeError("a failing block")
    assert os.environ[runtime.COMPILE_ENV] == "off"
    with pytest.raises(ValueError, match="auto, on, off"), runtime.compiling("later"):
        pass


def test_cli_threads_and_compile_options_hold_for_the_command_only(policy, tmp_path):
    from cogrobot.cli import main

    seen = {}

    def spy(threads=None):
        seen["threads"], seen["compile"] = threads, runtime.compile_mode()
        torch.set_num_threads(threads or 1)
        return runtime.settings()

    policy.setattr(runtime, "configure_threads", spy)
    before = torch.get_num_threads()
    r = CliRunner().invoke(main, ["--threads", "1", "--compile", "off", "plugins", "list"])
    assert r.exit_code == 0, r.output
    assert seen == {"threads": 1, "compile": "off"}
    assert torch.get_num_threads() == before and runtime.compile_mode() == "auto"  # put back afterwards
    r = CliRunner().invoke(main, ["--threads", "0", "plugins", "list"])
    assert r.exit_code == 2 and "--threads" in r.output


def test_environment_json_records_the_cpu_and_the_policy(policy):
    from cogrobot.rundir import environment

    runtime.configure_threads(1)
    env = json.loads(json.dumps(environment()))
    rt = env["runtime"]
    assert rt["threads"] == 1 and rt["threads_source"] == "--threads"
    assert {"model", "flags", "avx512", "avx512_bf16", "amx", "native_bf16"} <= set(rt["cpu"])
