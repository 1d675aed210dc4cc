"""Held-out validation of the generator trainings: scores in val.jsonl, the best weights exported, and the
exported model scoring the same through ``cogrobot.experiment.scoring`` (tiny dit-small, 5 x 16 x 16)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cogrobot.assembler import Assembler
from cogrobot.experiment.scoring import score_flow_run
from cogrobot.registry import get_registry
from cogrobot.rundir import RunDir
from cogrobot.train.tasks import train

#: Four steps, scored on three held-out clips every two.
SETS = ("train.steps=4", "train.eval_every=2", "train.eval_clips=3")


def test_generators_are_scored_on_held_out_clips(tmp_path, tiny, tiny_data):
    """Text-to-flow is scored as the run's evaluation samples it (sampling.flow_steps, here 1 against the video
    tasks' 3): the weights the score picks are the ones the evaluation scores best."""
    config = tiny.video_config(*SETS, "sampling.steps=3", "sampling.flow_steps=1")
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
    result, _ = score_flow_run(run, tiny_data, get_registry(), clips=3, seed=config.seed, steps=1)
    assert result["epe"]["mean"] == pytest.approx(min(r["epe"] for r in flow_rows), rel=1e-6)
    other, _ = score_flow_run(run, tiny_data, get_registry(), clips=3, seed=config.seed, steps=3)
    assert other["epe"]["mean"] != pytest.approx(result["epe"]["mean"], rel=1e-6)  # the steps matter (3e-5 apart here)
    assert result["epe_zero_flow"]["mean"] == pytest.approx(flow_rows[0]["epe_zero"], rel=1e-4)


def test_a_model_trained_on_another_flow_scale_is_scored_in_pixels():
    """A DIS-trained text-to-flow scored on exact-flow data: both draw flow on one scale per dataset, but not the
    same one. Its flow video must decode on its own scale, or its error is counted in the other data's units."""
    from cogrobot.data.flowviz import flow_to_video_tensor
    from cogrobot.data.store import FlowNormalizer
    from cogrobot.experiment.scoring import prediction_units
    from cogrobot.train.validation import clip_epe

    data = FlowNormalizer("dataset", 2.0, 0.5, "cogrobot")  # the scored data's scale
    trained = {"mode": "dataset", "max_mag": 4.0, "gamma": 0.5, "wheel": "cogrobot"}  # the model's
    flow = torch.randn(4, 2, 8, 8, generator=torch.Generator().manual_seed(0)).clamp(-1.5, 1.5)
    gt = flow_to_video_tensor(flow, 2.0)[None]  # the same motion, drawn on each scale
    pred = flow_to_video_tensor(flow, 4.0)[None]
    units = prediction_units(trained, data)
    assert (units.normalizer.max_mag, units.mag(2.0)) == (4.0, 4.0)
    right, zero = clip_epe(data, pred, gt, 2.0, units.normalizer, units.mag(2.0))
    wrong, _ = clip_epe(data, pred, gt, 2.0)  # read in the data's units: half the motion
    assert right < 0.05 < 0.3 < wrong and zero > 0.5
    # the ground truth the flow-to-video oracle reads is redrawn on the model's scale; alike scales: as it was
    from cogrobot.data.flowviz import flow_to_video

    motion = np.random.default_rng(0).uniform(-1.5, 1.5, (4, 8, 8, 2)).astype(np.float32)
    redrawn = units.redraw(flow_to_video(motion, 2.0, 0.5, "cogrobot"), 2.0, data)
    read = units.normalizer.decode(redrawn, 4.0)  # read as the model reads it: the same motion, in pixels
    assert np.abs(read - motion).max() < 0.1 < 0.5 < np.abs(units.normalizer.decode(redrawn, 2.0) - motion).max()
    same = flow_to_video(motion, 4.0, 0.5, "cogrobot")
    alike = FlowNormalizer("dataset", 4.0, 0.5, "cogrobot")
    assert prediction_units(trained, alike).redraw(same, 4.0, alike) is same
    clipwise = FlowNormalizer("clip", 2.0, 0.5, "cogrobot")  # scored on per-clip data: still its own scale
    assert prediction_units(trained, clipwise).mag(3.0) == 4.0
    per_clip_model = {**trained, "mode": "clip"}  # a model trained on per-clip scales follows the clip's
    clip_units = prediction_units(per_clip_model, clipwise)
    assert clip_units.normalizer is clipwise and clip_units.mag(3.0) == 3.0


def test_held_out_scores_composite_as_the_evaluation_does(tmp_path, tiny, tiny_data):
    """With flow-guided compositing (sampling.static_px) text-to-flow and flow-to-video are scored as the
    evaluation shows them. At a threshold no pixel reaches, every pixel is static: text-to-flow's scored flow is
    zero flow and flow-to-video's clip is the observed first frame held still; the generated scores sit beside."""
    from cogrobot.data.dataset import PreparedDataset
    from cogrobot.train.validation import clip_psnr, evenly_spaced

    config = tiny.video_config("train.steps=2", "train.eval_every=2", "train.eval_clips=3", "sampling.static_px=1e6")
    assembler, run = Assembler(config, get_registry()), RunDir(tmp_path)
    for task in ("autoencoder", "text-to-flow", "flow-to-video"):
        train(task, assembler, run, tiny_data, log=lambda s: None)
    (flow,) = [json.loads(ln) for ln in run.training("text-to-flow").val_file.read_text().splitlines()]
    assert flow["epe"] == pytest.approx(flow["epe_zero"], rel=1e-5) and flow["epe_raw"] != pytest.approx(flow["epe"])
    (video,) = [json.loads(ln) for ln in run.training("flow-to-video").val_file.read_text().splitlines()]
    val = PreparedDataset(tiny_data, "val")
    still = []
    for i in evenly_spaced(len(val), 3):
        clip = val[i]["video"][None]
        still.append(clip_psnr(clip[:, :1].expand_as(clip), clip))
    assert video["psnr"] == pytest.approx(float(np.mean(still)), rel=1e-4)
    assert video["psnr_raw"] != pytest.approx(video["psnr"])


def test_the_compositing_threshold_keys_only_trainings_it_scores():
    """sampling.static_px is part of a generator training's key only where held-out scores apply it."""
    from cogrobot.config import BARE_CONFIG, load_config
    from cogrobot.experiment.stages import _train_fingerprint

    def key(task, *sets):  # every other field at its code default (static_px 0)
        return _train_fingerprint(task, load_config(BARE_CONFIG, sets=list(sets)))

    assert key("flow-to-video", "sampling.static_px=1.5") == key("flow-to-video", "sampling.static_px=0")
    scored = ("train.eval_every=100",)
    assert key("flow-to-video", *scored, "sampling.static_px=1.5") != key("flow-to-video", *scored)
    assert key("text-to-flow", *scored, "sampling.static_px=1.5") != key("text-to-flow", *scored)
    assert key("sft", *scored, "sampling.static_px=1.5") == key("sft", *scored)
