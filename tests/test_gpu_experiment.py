"""scripts/gpu_experiment.py: its config resolves, and `tables` collects finished and unfinished ablations."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import torch

from cogrobot.config import load_config, resolve
from cogrobot.eval.evaluate import VideoEvaluator, write_metrics
from cogrobot.registry import get_registry

ROOT = Path(__file__).resolve().parent.parent


def _script():
    spec = importlib.util.spec_from_file_location("gpu_experiment", ROOT / "scripts" / "gpu_experiment.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_gpu_config_resolves_and_matches_its_generator():
    cfg = resolve(load_config(ROOT / "configs" / "gpu-transfer-cube.yaml"), get_registry())
    gen = cfg.generator.params
    assert (gen["height"], gen["width"], gen["frames"]) == (cfg.data.size, cfg.data.size, cfg.data.num_frames)
    assert cfg.sampling.static_px > 0 and not cfg.train.cache_latents


def _run(root: Path, flow: bool, seed: int) -> None:
    """A fake run folder as `cogrobot ablate` leaves it: config, log events, a done record, metrics."""
    g = torch.Generator().manual_seed(seed)
    gt = torch.rand(3, 5, 3, 16, 16, generator=g)
    pred = (gt + 0.1 * torch.randn(gt.shape, generator=g)).clamp(0, 1)
    flow_gt = torch.randn(3, 4, 16, 16, 2, generator=g)
    ev = VideoEvaluator()
    ev.update(
        pred,
        gt,
        flow_gt + 0.1 if flow else None,
        flow_gt,
        ["ep0@0", "ep0@16", "ep1@0"],
        pred_from_gt_flow=gt if flow else None,
        reconstruction=gt,
    )
    root.mkdir(parents=True)
    (root / "config.yaml").write_text("name: x\n")
    write_metrics(ev.result(), root / "metrics.json", root / "metrics.md")
    events = [{"stage": "video", "event": "done", "seconds": 12.34}, {"stage": "evaluate", "event": "done"}]
    (root / "log.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events) + '{"cut by a timeo')
    (root / "stages" / "prepare").mkdir(parents=True)
    (root / "stages" / "prepare" / "done.json").write_text(json.dumps({"seconds": 3.0, "path": str(root)}))


def test_tables_collect_both_runs(tmp_path):
    ablate, out = tmp_path / "ablate", tmp_path / "out"
    _run(ablate / "gpu-transfer-cube" / "conditioner-concat" / "seed0", True, 0)
    _run(ablate / "gpu-transfer-cube" / "conditioner-none" / "seed0", False, 1)
    (tmp_path / "timings.tsv").write_text("setup\t1.5\ndemos\t20.25\n")
    _script().main(["tables", str(ablate), str(out), "--timings", str(tmp_path / "timings.tsv")])
    text = (out / "ablation.md").read_text()
    assert "| gpu-transfer-cube | conditioner=none (SFT) |" in text
    assert "| gpu-transfer-cube | conditioner=concat (flow) |" in text
    assert "PSNR of the autoencoder (ceiling) | PSNR from GT flow |" in text
    assert "| psnr | " in text and "Not finished" not in text
    for short in ("flow", "sft"):
        assert json.loads((out / short / "metrics.json").read_text())["n_clips"] == 3
        assert (out / short / "metrics.md").is_file()
    timings = json.loads((out / "timings.json").read_text())
    assert timings["script"] == {"setup": 1.5, "demos": 20.25}
    assert timings["runs"]["flow"]["stages"] == {"video": 12.3}
    assert timings["runs"]["flow"]["reused"] == ["prepare"]
    assert len(list(out.rglob("*"))) <= 8 + 2  # the device tool returns 8 files (and the two folders)


def test_tables_after_a_timeout_say_what_is_missing(tmp_path):
    ablate, out = tmp_path / "ablate", tmp_path / "out"
    _run(ablate / "gpu-transfer-cube" / "conditioner-concat" / "seed0", True, 0)
    (ablate / "gpu-transfer-cube" / "conditioner-none" / "seed0").mkdir(parents=True)
    (ablate / "gpu-transfer-cube" / "conditioner-none" / "seed0" / "config.yaml").write_text("name: x\n")
    _script().main(["tables", str(ablate), str(out)])
    text = (out / "ablation.md").read_text()
    assert "conditioner=concat (flow)" in text and "Not finished: conditioner=none (SFT)" in text
    assert not (out / "sft").exists()
