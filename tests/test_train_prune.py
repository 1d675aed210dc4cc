"""``cogrobot train prune``: finished trainings give back all but their newest checkpoints; nothing else is touched."""

import json
import os
from pathlib import Path

from click.testing import CliRunner

from cogrobot.cli import main
from cogrobot.train.state import latest, list_checkpoints


def _training(root: Path, steps=(100, 200, 300), finished=True, latents=False) -> Path:
    for s in steps:
        ck = root / "checkpoints" / f"step-{s:08d}"
        ck.mkdir(parents=True)
        (ck / "state.json").write_text("{}")
        (ck / "optimizer.safetensors").write_bytes(b"x" * 600_000)
    if finished:
        (root / "model").mkdir(parents=True)
        (root / "model/model.safetensors").write_bytes(b"w" * 10)
        (root / "summary.json").write_text(json.dumps({"steps": max(steps)}))
    if latents:
        (root / "latents/abc").mkdir(parents=True)
        (root / "latents/abc/video.safetensors").write_bytes(b"l" * 500)
    return root


def test_prune_keeps_the_newest_checkpoint_of_finished_trainings_only(tmp_path):
    done = _training(tmp_path / "runs/a/train/policy")
    running = _training(tmp_path / "runs/b/train/policy", finished=False)
    shared = _training(tmp_path / "runs/cache/ae-1/train/autoencoder", steps=(10, 20), latents=True)
    (tmp_path / "runs/c/train").mkdir(parents=True)
    os.symlink(shared, tmp_path / "runs/c/train/autoencoder")  # a run's link to a shared training: counted once
    runner = CliRunner()

    dry = runner.invoke(main, ["train", "prune", str(tmp_path / "runs"), "--dry-run"])
    assert dry.exit_code == 0, dry.output
    assert f"{running}: not finished, left whole" in dry.output
    assert (
        f"{done}: would delete 2 folders (1.2 MB)" in dry.output and "3 trainings; would delete 0.00 GB" in dry.output
    )
    assert len(list_checkpoints(done.joinpath("checkpoints"))) == 3, "a dry run deletes nothing"

    res = runner.invoke(main, ["train", "prune", str(tmp_path / "runs")])
    assert res.exit_code == 0, res.output
    assert [p.name for p in list_checkpoints(done / "checkpoints")] == ["step-00000300"]
    assert latest(shared / "checkpoints").name == "step-00000020" and len(list_checkpoints(shared / "checkpoints")) == 1
    assert len(list_checkpoints(running / "checkpoints")) == 3, "a training that has not finished keeps everything"
    assert (done / "model/model.safetensors").is_file() and (shared / "latents/abc").is_dir(), "latents only if asked"
    assert "3 trainings; deleted 0.00 GB" in res.output

    own = tmp_path / "runs/d/train/latents/abc"  # a run's own latent cache (a shipped autoencoder, none linked)
    own.mkdir(parents=True)
    (own / "video.safetensors").write_bytes(b"l" * 500)
    res = runner.invoke(main, ["train", "prune", str(tmp_path / "runs"), "--latents"])
    assert res.exit_code == 0 and not (shared / "latents").exists() and not own.exists(), res.output
    assert runner.invoke(main, ["train", "prune", str(tmp_path / "runs"), "--keep", "0"]).exit_code == 2


def test_prune_leaves_an_extended_training_whole_and_counts_each_training_once(tmp_path, monkeypatch):
    """A finished training resumed to more steps (--resume --steps N) has a summary from its first segment: once it
    writes a checkpoint past that summary it is not finished. A root given twice, through a link or as '.', and
    --keep N are honoured; a folder with no training is a one-line error."""
    extended = _training(tmp_path / "runs/a/train/policy", steps=(100, 200, 300))
    (extended / "summary.json").write_text(json.dumps({"steps": 200}))  # the first segment's summary
    done = _training(tmp_path / "runs/b/train/policy", steps=(100, 200, 300, 400))
    os.symlink(tmp_path / "runs", tmp_path / "link")
    runner = CliRunner()
    res = runner.invoke(main, ["train", "prune", str(tmp_path / "runs"), str(tmp_path / "link"), "--keep", "2"])
    assert res.exit_code == 0, res.output
    assert f"{extended}: not finished, left whole" in res.output and "2 trainings; deleted 0.00 GB" in res.output
    assert [p.name for p in list_checkpoints(done / "checkpoints")] == ["step-00000300", "step-00000400"]
    assert len(list_checkpoints(extended / "checkpoints")) == 3
    monkeypatch.chdir(done)  # inside a training folder
    assert "1 trainings; deleted" in runner.invoke(main, ["train", "prune", "."]).output
    assert [p.name for p in list_checkpoints(done / "checkpoints")] == ["step-00000400"]
    (tmp_path / "empty").mkdir()
    res = runner.invoke(main, ["train", "prune", str(tmp_path / "empty")])
    assert res.exit_code == 1 and "no training folder (<run>/train/<task>/ with checkpoints/) under" in res.output
