"""Held-out validation of the generator trainings: scores in val.jsonl, the best weights exported, and the
exported model scoring the same through ``cogrobot.experiment.scoring`` (tiny dit-small, 5 x 16 x 16)."""

from __future__ import annotations

import json

import pytest

from cogrobot.assembler import Assembler
from cogrobot.config import BARE_CONFIG, load_config
from cogrobot.data.episodes import write_episode
from cogrobot.data.prepare import prepare_dataset
from cogrobot.data.synthetic import synthetic_episode
from cogrobot.experiment.scoring import score_flow_run
from cogrobot.plugins.flow_opencv import DISFlow
from cogrobot.registry import get_registry
from cogrobot.rundir import RunDir
from cogrobot.train.tasks import train

SETS = [
    "generator.size=tiny",
    "generator.frames=5",
    "generator.height=16",
    "generator.width=16",
    "text_encoder.tiny_random=true",
    "text_encoder.max_tokens=8",
    "train.batch_size=4",
    "train.progress=false",
    "train.warmup_steps=1",
    "train.steps=4",
    "train.eval_every=2",
    "train.eval_clips=3",
]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("val")
    for i in range(3):
        ep = synthetic_episode(steps=30, size=32, velocity=(1.0 + 0.5 * i, 0.5), seed=i, instruction=f"task {i % 2}")
        write_episode(root / "eps" / f"ep{i}.hdf5", ep)
    prepare_dataset(
        root / "eps",
        root / "data",
        {"size": 16, "num_frames": 5, "workers": 1, "val_fraction": 0.34},
        DISFlow(),
        progress=False,
    )
    return root / "data"


def test_generators_are_scored_on_held_out_clips(tmp_path, data):
    config = load_config(BARE_CONFIG, {"generator": "dit-small", "text_encoder": "t5", "conditioner": "concat"}, SETS)
    assembler, run = Assembler(config, get_registry()), RunDir(tmp_path)
    for task in ("autoencoder", "text-to-flow", "sft"):
        summary = train(task, assembler, run, data, log=lambda s: None)
        rows = [json.loads(ln) for ln in run.training(task).val_file.read_text().splitlines()]
        assert [r["step"] for r in rows] == [2, 4]
        metric = summary["validation"]["metric"]
        assert metric == ("epe" if task == "text-to-flow" else "psnr")
        best = (min if metric == "epe" else max)(r[metric] for r in rows)
        assert summary["validation"]["best"] == pytest.approx(best)
    # the exported text-to-flow model is the best-scoring one: scoring it again gives its recorded EPE
    flow_rows = [json.loads(ln) for ln in run.training("text-to-flow").val_file.read_text().splitlines()]
    result, _ = score_flow_run(run, data, get_registry(), clips=3, seed=config.seed)
    assert result["epe"]["mean"] == pytest.approx(min(r["epe"] for r in flow_rows), rel=1e-4)
    assert result["epe_zero_flow"]["mean"] == pytest.approx(flow_rows[0]["epe_zero"], rel=1e-4)
