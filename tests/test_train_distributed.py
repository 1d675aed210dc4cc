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

from cogrobot.data.episodes import write_episode
from cogrobot.data.prepare import prepare_dataset
from cogrobot.data.synthetic import synthetic_episode
from cogrobot.plugins.flow_opencv import DISFlow

pytestmark = pytest.mark.slow
COGROBOT = str(Path(sys.executable).with_name("cogrobot"))
ARGS = ["--generator", "dit-small", "--text-encoder", "t5", "--conditioner", "none"]
for _s in [
    "generator.size=tiny",
    "generator.frames=5",
    "generator.height=16",
    "generator.width=16",
    "text_encoder.tiny_random=true",
    "text_encoder.max_tokens=8",
    "train.batch_size=4",
    "train.log_every=1",
    "train.checkpoint_every=5",
    "train.progress=false",
    "train.warmup_steps=5",
]:
    ARGS += ["--set", _s]


def _env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}


def _losses(folder: Path) -> dict[int, float]:
    rows = [json.loads(ln) for ln in (folder / "log.jsonl").read_text().splitlines() if ln.strip()]
    return {r["step"]: r["loss"] for r in rows}


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    root = tmp_path_factory.mktemp("dist")
    for i in range(3):
        write_episode(root / "eps" / f"ep{i}.hdf5", synthetic_episode(steps=30, size=32, seed=i, instruction="go"))
    prepare_dataset(
        root / "eps",
        root / "data",
        {"size": 16, "num_frames": 5, "workers": 1, "val_fraction": 0.34},
        DISFlow(),
        progress=False,
    )
    for run in ("ref", "killed", "ddp"):
        subprocess.run(
            [
                COGROBOT,
                "train",
                "autoencoder",
                "--data",
                str(root / "data"),
                "--run-dir",
                str(root / run),
                *ARGS,
                "--steps",
                "2",
            ],
            check=True,
            env=_env(),
            capture_output=True,
            timeout=300,
        )
    return root


def _train(root: Path, run: str, *extra: str) -> list[str]:
    return [
        COGROBOT,
        "train",
        "text-to-flow",
        "--data",
        str(root / "data"),
        "--run-dir",
        str(root / run),
        *ARGS,
        *extra,
    ]


def test_cli_sigkill_then_resume_repeats_the_losses(prepared):
    subprocess.run(_train(prepared, "ref", "--steps", "40"), check=True, env=_env(), capture_output=True, timeout=600)
    folder = prepared / "killed" / "train" / "text-to-flow"
    proc = subprocess.Popen(
        _train(prepared, "killed", "--steps", "40"), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.time() + 300
    while time.time() < deadline and not (folder / "checkpoints" / "step-00000010").is_dir():
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert max(_losses(folder)) < 40, "the training finished before it could be killed"
    subprocess.run(
        _train(prepared, "killed", "--steps", "40", "--resume"),
        check=True,
        env=_env(),
        capture_output=True,
        timeout=600,
    )
    ref = _losses(prepared / "ref" / "train" / "text-to-flow")
    assert sorted(ref) == list(range(1, 41)) and _losses(folder) == ref


def test_torchrun_two_ranks_train_a_generator_and_rank0_writes(prepared):
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        *_train(prepared, "ddp", "--steps", "6"),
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
