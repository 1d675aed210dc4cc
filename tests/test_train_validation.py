"""Held-out validation of the generator trainings: scores in val.jsonl, the best weights exported, and the
exported model scoring the same through ``cogrobot.experiment.scoring`` (tiny dit-small, 5 x 16 x 16)."""

from __future__ import annotations

import json

import pytest

from cogrobot.assembler import Assembler
from cogrobot.experiment.scoring import score_flow_run
from cogrobot.registry import get_registry
from cogrobot.rundir import RunDir
from cogrobot.train.tasks import train

#: Four steps, scored on three held-out clips every two.
SETS = ("train.steps=4", "train.eval_every=2", "train.eval_clips=3")


def test_generators_are_scored_on_held_out_clips(tmp_path, tiny, tiny_data):
    config = tiny.video_config(*SETS)
    assembler, run = Assembler(config, get_registry()), RunDir(tmp_path)
    for task in ("autoencoder", "text-to-flow", "sft"):
        summary = train(task, assembler, run, tiny_data, log=lambda s: None)
        rows = [json.loads(ln) for ln in run.training(task).val_file.read_text().splitlines()]
        assert [r["step"] for r in rows] == [2, 4]
        metric = summary["validation"]["metric"]
        assert metric == ("epe" if task == "text-to-flow" else "psnr")
        best = (min if metric == "epe" else max)(r[metric] for r in rows)
        assert summary["validation"]["best"] == pytest.approx(best)
    # the exported text-to-flow model is the best-scoring one: scoring it again gives its recorded EPE
    flow_rows = [json.loads(ln) for ln in run.training("text-to-flow").val_file.read_text().splitlines()]
    result, _ = score_flow_run(run, tiny_data, get_registry(), clips=3, seed=config.seed)
    assert result["epe"]["mean"] == pytest.approx(min(r["epe"] for r in flow_rows), rel=1e-4)
    assert result["epe_zero_flow"]["mean"] == pytest.approx(flow_rows[0]["epe_zero"], rel=1e-4)
