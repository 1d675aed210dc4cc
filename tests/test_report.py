"""report.html content: self-contained, every section present, logs parsed, animations encoded."""

from __future__ import annotations

import base64
import io
import json
import re

import numpy as np
import pytest
import torch
from PIL import Image

from cogrobot.eval.animate import Animation, side_by_side, to_frames
from cogrobot.eval.evaluate import evaluate
from cogrobot.eval.report import Sample, read_logs, write_report


def moving_square(n=9, s=32, speed=1):
    v = np.zeros((n, s, s, 3), np.uint8)
    v[..., 2] = 60
    for i in range(n):
        v[i, 10:18, 2 + speed * i : 10 + speed * i] = (230, 180, 40)
    return v


def make_report(run_dir, with_rollouts=True):
    from cogrobot.data.flowviz import flow_to_video

    gt, pred = moving_square(), moving_square(speed=2)
    flow = np.zeros((8, 32, 32, 2), np.float32)
    flow[:, 10:18, 2:10, 0] = np.arange(1, 9)[:, None, None]
    fv = flow_to_video(flow, max_mag=8.0)
    vid = lambda a: torch.from_numpy(a).permute(0, 3, 1, 2)[None]  # noqa: E731
    metrics = evaluate(
        vid(pred), vid(gt), flow_pred=torch.from_numpy(flow)[None] / 2, flow_gt=torch.from_numpy(flow)[None]
    )
    log = run_dir / "logs" / "train.jsonl"
    log.parent.mkdir(parents=True)
    lines = [json.dumps({"step": i, "loss": 1 / (1 + i), "stage": "text-to-flow"}) for i in range(20)]
    lines += [json.dumps({"step": i, "loss": 0.5 / (1 + i), "stage": "flow-to-video"}) for i in range(20)]
    lines += [json.dumps({"event": "checkpoint", "step": 19}), '{"step": 20, "lo']  # an event and a cut-off line
    log.write_text("\n".join(lines) + "\n")
    samples = [
        Sample("val-0", gt, fv, fv, pred, text="lift the pot <with> both arms"),
        Sample("val-1", torch.from_numpy(gt).permute(0, 3, 1, 2).float() / 255, fv, None, pred),
    ]
    rollouts = [Animation("rollout 0", [("predicted plan", pred), ("executed", gt[:5])])] if with_rollouts else None
    return write_report(run_dir / "report.html", "name: demo\nseed: 0\n", run_dir / "logs", metrics, samples, rollouts)


def gifs(page: str) -> list[Image.Image]:
    return [
        Image.open(io.BytesIO(base64.b64decode(b))) for b in re.findall(r'src="data:image/gif;base64,([^"]+)"', page)
    ]


def test_report_is_self_contained_with_all_sections(tmp_path):
    path = make_report(tmp_path / "run")
    page = path.read_text()
    assert path == tmp_path / "run" / "report.html"
    for heading in ("Metrics", "Loss curves", "Validation samples", "Policy rollouts", "Config"):
        assert f"<h2>{heading}</h2>" in page
    assert not re.search(r'(src|href)="(?!data:)', page) and "<script" not in page and "<link" not in page
    assert "PSNR (dB)" in page and page.count("<td>unavailable</td>") == 2  # LPIPS and FVD, no weights here
    assert "lift the pot &lt;with&gt; both arms" in page and "generated flow (n/a)" in page
    assert "1 unreadable log lines skipped" in page
    anims = gifs(page)
    assert len(anims) == 3
    # 4 panels of 32 px + 3 gaps; 9 frames; the rollout holds its short panel's last frame to 9 frames
    assert anims[0].size == (4 * 32 + 3 * 2, 32) and anims[0].n_frames == 9
    assert anims[2].size == (2 * 32 + 2, 32) and anims[2].n_frames == 9
    png = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    assert len(png) == 1 and Image.open(io.BytesIO(base64.b64decode(png[0]))).size[0] > 300


def test_report_without_rollouts_or_metrics(tmp_path):
    page = make_report(tmp_path / "run", with_rollouts=False).read_text()
    assert "Policy rollouts" not in page
    bare = write_report(tmp_path / "bare" / "report.html", "name: x\n", [], None, []).read_text()
    assert "No metrics were computed" in bare and "No loss records" in bare and "No validation samples" in bare


def test_read_logs_groups_by_stage_and_skips_bad_lines(tmp_path):
    f = tmp_path / "log.jsonl"
    f.write_text('{"step": 2, "loss": 0.5}\n{"step": 1, "loss": 1.0}\nnot json\n{"step": 1, "loss": true}\n')
    curves, bad = read_logs(f)
    assert curves == {"train": [(1.0, 1.0), (2.0, 0.5)]} and bad == 1
    (tmp_path / "stages" / "ae").mkdir(parents=True)
    (tmp_path / "stages" / "ae" / "train.jsonl").write_text('{"step": 0, "loss": 2.0, "stage": "autoencoder"}\n')
    curves, bad = read_logs(tmp_path)  # a run directory: every *.jsonl below it
    assert curves == {"train": [(1.0, 1.0), (2.0, 0.5)], "autoencoder": [(0.0, 2.0)]} and bad == 1
    curves, bad = read_logs([{"step": 0, "loss": 3, "stage": "autoencoder"}])
    assert curves == {"autoencoder": [(0.0, 3.0)]} and bad == 0


def test_panel_layouts_and_errors():
    a = np.zeros((3, 8, 8, 3), np.uint8)
    assert to_frames(torch.ones(3, 3, 8, 8)).tolist() == np.full((3, 8, 8, 3), 255, np.uint8).tolist()
    assert side_by_side([a, None, np.zeros((2, 16, 16, 3), np.uint8)]).shape == (3, 8, 8 * 3 + 4, 3)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        to_frames(torch.full((2, 3, 8, 8), -1.0))
    with pytest.raises(ValueError, match="at least one panel"):
        side_by_side([None, None])


def test_docs_usage_example_runs(tmp_path, monkeypatch):
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "evaluation.md").read_text()
    code = re.findall(r"```python\n(.*?)```", doc, re.S)
    assert len(code) == 1
    monkeypatch.chdir(tmp_path)
    exec(compile(code[0], "docs/evaluation.md", "exec"), {})
    metrics = json.loads((tmp_path / "runs" / "example" / "metrics.json").read_text())
    assert metrics["n_clips"] == 4 and metrics["metrics"]["psnr"]["mean"] > 20
    assert len(gifs((tmp_path / "runs" / "example" / "report.html").read_text())) == 2


def test_a_runs_trainings_are_read_through_links_and_labelled_by_stage(tmp_path):
    """Issue 16 item 14: train/autoencoder and train/text-to-flow are links into runs/cache; their curves are
    read through them, each labelled by its training, and the samples come from more than one episode."""
    from cogrobot.rundir import RunDir
    from cogrobot.train.validation import spread_over_episodes

    run = RunDir(tmp_path / "run")
    for task in ("autoencoder", "text-to-flow"):
        shared = tmp_path / "cache" / f"{task}-0123"
        shared.mkdir(parents=True)
        (shared / "log.jsonl").write_text("".join(json.dumps({"step": i, "loss": 1.0 / i}) + "\n" for i in (1, 2)))
        (tmp_path / "run" / "train").mkdir(parents=True, exist_ok=True)
        run.training(task).root.symlink_to(shared, target_is_directory=True)
    run.training("flow-to-video").root.mkdir()
    run.training("flow-to-video").log_file.write_text('{"step": 1, "loss": 0.5}\n')
    run.training("policy").root.mkdir()
    run.training("policy").log_file.write_text('{"step": 3, "loss": 0.25}\n')
    (run.root / "train" / "latents").mkdir()  # a latent cache: no training
    logs = run.training_logs()
    assert list(logs) == ["autoencoder", "text-to-flow", "flow-to-video", "policy"]
    curves, bad = read_logs(logs)
    assert curves["text-to-flow"] == [(1.0, 1.0), (2.0, 0.5)] and curves["policy"] == [(3.0, 0.25)] and bad == 0
    page = write_report(run.report_file, "name: x\n", logs, None, []).read_text()
    assert 'alt="loss curves: autoencoder, text-to-flow, flow-to-video, policy"' in page
    assert "autoencoder (2 steps, last loss 0.5)" in page
    episode_of = [0, 0, 0, 0, 1, 1, 2]
    assert spread_over_episodes([0, 2, 3, 5, 6], episode_of, 2) == [0, 5]  # not 0 and 2, both of episode 0
    assert spread_over_episodes([0, 2, 3, 5, 6], episode_of, 4) == [0, 2, 5, 6]
    assert spread_over_episodes([0, 1], episode_of, 5) == [0, 1] and spread_over_episodes([0, 1], episode_of, 0) == []
