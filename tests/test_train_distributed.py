"""The real CLI in subprocesses (slow): SIGKILL + --resume of a generator training, and torchrun with 2 ranks.

The fast versions of both checks run on a toy task in tests/test_train_loop.py.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow
COGROBOT = str(Path(sys.executable).with_name("cogrobot"))


def _env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}


def _losses(folder: Path) -> dict[int, float]:
    rows = [json.loads(ln) for ln in (folder / "log.jsonl").read_text().splitlines() if ln.strip()]
    return {r["step"]: r["loss"] for r in rows}


#: This file's own train settings: a checkpoint every 5 steps (the kill waits for step 10), 5 warm-up steps.
SETS = ("train.checkpoint_every=5", "train.warmup_steps=5")


@pytest.fixture(scope="module")
def args(tiny, tiny_data) -> list[str]:
    """``cogrobot train`` options of a tiny video run on the tiny dataset."""
    return ["--data", str(tiny_data), *tiny.video_args(*SETS)]


@pytest.fixture(scope="module")
def prepared(tmp_path_factory, args):
    """Three run directories (ref, killed, ddp), each with its autoencoder trained."""
    root = tmp_path_factory.mktemp("dist")
    for run in ("ref", "killed", "ddp"):
        subprocess.run(
            [COGROBOT, "train", "autoencoder", "--run-dir", str(root / run), *args, "--steps", "2"],
            check=True,
            env=_env(),
            capture_output=True,
            timeout=300,
        )
    return root


def _train(root: Path, args: list[str], run: str, *extra: str) -> list[str]:
    return [COGROBOT, "train", "text-to-flow", "--run-dir", str(root / run), *args, *extra]


def test_cli_sigkill_then_resume_repeats_the_losses(prepared, args):
    subprocess.run(
        _train(prepared, args, "ref", "--steps", "40"), check=True, env=_env(), capture_output=True, timeout=600
    )
    folder = prepared / "killed" / "train" / "text-to-flow"
    proc = subprocess.Popen(
        _train(prepared, args, "killed", "--steps", "40"),
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 300
    while time.time() < deadline and not (folder / "checkpoints" / "step-00000010").is_dir():
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert max(_losses(folder)) < 40, "the training finished before it could be killed"
    subprocess.run(
        _train(prepared, args, "killed", "--steps", "40", "--resume"),
        check=True,
        env=_env(),
        capture_output=True,
        timeout=600,
    )
    ref = _losses(prepared / "ref" / "train" / "text-to-flow")
    assert sorted(ref) == list(range(1, 41)) and _losses(folder) == ref


def test_torchrun_two_ranks_train_a_generator_and_rank0_writes(prepared, args):
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        *_train(prepared, args, "ddp", "--steps", "6"),
    ]
    res = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    folder = prepared / "ddp" / "train" / "text-to-flow"
    assert sorted(_losses(folder)) == list(range(1, 7))  # one writer: every step logged once
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["global_batch"] == 4
    assert [p.name for p in (folder / "checkpoints").iterdir()] and not [
        p for p in folder.rglob(".*") if p.name != ".gitkeep"
    ]
