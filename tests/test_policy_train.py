"""``cogrobot train policy`` end to end: episodes on disk -> Trainer -> a loadable policy with its normalisers."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cogrobot import checkpoint
from cogrobot.assembler import Assembler
from cogrobot.cli import main
from cogrobot.config import BARE_CONFIG, load_config
from cogrobot.core.errors import ConfigError
from cogrobot.data.episodes import write_episode
from cogrobot.data.synthetic import synthetic_episode
from cogrobot.policy.model import TINY
from cogrobot.policy.train import build_policy_task
from cogrobot.registry import get_registry
from cogrobot.rundir import load_policy


def test_train_policy_writes_a_loadable_model_and_resumes(tmp_path, tiny):
    episodes = tmp_path / "episodes"
    eps = [synthetic_episode(12, size=24, seed=i, dim=6) for i in range(2)]
    for i, ep in enumerate(eps):
        write_episode(episodes / f"ep{i}.hdf5", ep)
    run = tmp_path / "run"
    args = ["train", "policy", "--episodes", str(episodes), "--run-dir", str(run)]
    args += tiny.args("train.warmup_steps=0", policy="goal-diffusion")
    result = CliRunner().invoke(main, [*args, "--steps", "2"])
    assert result.exit_code == 0, result.output
    out = run / "train" / "policy"
    open_loop = json.loads((out / "open_loop.json").read_text())["open_loop_mse"]
    assert np.isfinite(open_loop) and open_loop > 0
    data = json.loads((out / "data.json").read_text())
    assert data["files"] == 2 and data["samples"] == 24 and data["goal_horizon"] == 32
    policy = checkpoint.load(out / "model", get_registry())
    again_loaded = load_policy(run, get_registry())
    assert not again_loaded.training and again_loaded.name == "goal-diffusion"
    torch.testing.assert_close(again_loaded.action_norm.max, policy.action_norm.max)
    assert policy.name == "goal-diffusion" and policy.action_dim == 6 and policy.image_size == TINY["image_size"]
    acts = np.concatenate([e.action for e in eps])
    torch.testing.assert_close(policy.action_norm.min, torch.from_numpy(acts.min(0)))
    torch.testing.assert_close(policy.action_norm.max, torch.from_numpy(acts.max(0)))
    s = TINY["image_size"]
    chunk = policy.eval().predict(torch.rand(1, 2, 3, s, s), torch.zeros(1, 2, 6), torch.rand(1, 3, s, s))
    assert chunk.shape == (1, TINY["horizon"], 6) and torch.isfinite(chunk).all()

    again = CliRunner().invoke(main, [*args, "--steps", "3"])
    assert again.exit_code == 2 and "already holds checkpoints" in again.output
    resumed = CliRunner().invoke(main, [*args, "--steps", "3", "--resume"])
    assert resumed.exit_code == 0, resumed.output
    steps = [json.loads(line)["step"] for line in (out / "log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3]


def test_train_policy_errors_are_one_line(tmp_path):
    empty = tmp_path / "none"
    empty.mkdir()
    result = CliRunner().invoke(main, ["train", "policy", "--episodes", str(empty), "--policy", "goal-diffusion"])
    assert result.exit_code == 2 and "no episode files" in result.output
    write_episode(empty / "ep.hdf5", synthetic_episode(6, size=16, dim=4))
    result = CliRunner().invoke(main, ["train", "policy", "--episodes", str(empty), "--run-dir", str(tmp_path / "r")])
    assert result.exit_code == 2 and "has no policy" in result.output
    with pytest.raises(ConfigError, match="no trained policy"):
        load_policy(tmp_path / "r", get_registry())


def test_diffusion_policy_task_has_no_goals(tmp_path, tiny):
    write_episode(tmp_path / "ep.hdf5", synthetic_episode(10, size=16, dim=4))
    config = load_config(BARE_CONFIG, {"policy": "diffusion-policy"}, tiny.sets(policy="diffusion-policy"))
    task, dataset, paths = build_policy_task(Assembler(config, get_registry()), tmp_path)
    assert not task.model.uses_goal and not dataset.with_goal and len(paths) == 1
    batch = next(iter(task.loader(0)))
    assert batch.goal is None and batch.actions.shape == (8, TINY["horizon"], 4)
    assert torch.isfinite(task.loss(batch))


def test_held_out_episodes_are_the_data_split_and_score_a_validation_curve(tmp_path, tiny):
    from cogrobot.data.clips import split_episodes

    episodes = tmp_path / "episodes"
    eps = [synthetic_episode(10, size=24, seed=i, dim=5) for i in range(4)]
    for i, ep in enumerate(eps):
        write_episode(episodes / f"ep{i}.hdf5", ep)
    sets = ["policy.val_fraction=0.25", "data.seed=3", "train.eval_every=1", "train.eval_clips=6", "train.steps=3"]
    config = tiny.config(*sets, policy="goal-diffusion")
    from cogrobot.policy.train import train_policy
    from cogrobot.rundir import RunDir

    summary = train_policy(Assembler(config, get_registry()), RunDir(tmp_path / "run"), episodes, log=lambda m: None)
    out = tmp_path / "run" / "train" / "policy"
    want = sorted(n for n, part in split_episodes([f"ep{i}" for i in range(4)], 0.25, 3).items() if part == "val")
    data = json.loads((out / "data.json").read_text())
    assert data["held_out"] == want and len(want) == 1 and data["files"] == 4 and data["train_files"] == 3
    assert data["samples"] == 30 and data["val_samples"] == 10 and data["split_seed"] == 3
    curve = [json.loads(line) for line in (out / "val.jsonl").read_text().splitlines()]
    assert [r["step"] for r in curve] == [1, 2, 3] and all(np.isfinite(r["open_loop_mse"]) for r in curve)
    best = min(curve, key=lambda r: r["open_loop_mse"])
    assert summary["validation"]["best_step"] == best["step"] and summary["validation"]["metric"] == "open_loop_mse"
    held_out = json.loads((out / "open_loop.json").read_text())
    assert held_out["held_out"]["open_loop_mse"] == pytest.approx(best["open_loop_mse"], rel=1e-5)  # the best model
    policy = load_policy(tmp_path / "run", get_registry())
    train_acts = np.concatenate([e.action for i, e in enumerate(eps) if f"ep{i}" not in want])
    torch.testing.assert_close(policy.action_norm.min, torch.from_numpy(train_acts.min(0)))  # fitted without it
    torch.testing.assert_close(policy.action_norm.max, torch.from_numpy(train_acts.max(0)))


def test_held_out_split_is_disjoint_and_training_stops_when_the_held_out_error_stops_improving(tmp_path, tiny):
    """patience=2 with a learning rate too small to move a float32 weight: the held-out error never improves
    after its first evaluation, so the training stops at step 3 of 50 and keeps step 1's weights."""
    from cogrobot.policy.train import build_policy_training, train_policy
    from cogrobot.rundir import RunDir

    episodes = tmp_path / "episodes"
    for i in range(5):
        write_episode(episodes / f"ep{i}.hdf5", synthetic_episode(8, size=24, seed=i, dim=5))
    sets = ["policy.val_fraction=0.4", "train.eval_every=1", "train.eval_clips=4", "train.patience=2"]
    sets += ["train.steps=50", "train.lr=1e-30", "train.warmup_steps=0", "train.checkpoint_every=100"]
    config = tiny.config(*sets, policy="goal-diffusion")
    _, data = build_policy_training(Assembler(config, get_registry()), episodes)
    train_names, val_names = set(data.train.names), set(data.val.names)
    assert val_names == set(data.held_out) and len(val_names) == 2 and not train_names & val_names
    assert train_names | val_names == {f"ep{i}" for i in range(5)}
    assert data.val.goals.augment == 0.0 and len(data.val) == 16

    logs = []
    summary = train_policy(Assembler(config, get_registry()), RunDir(tmp_path / "run"), episodes, log=logs.append)
    assert summary["steps"] == 3 and summary["validation"]["best_step"] == 1, summary
    assert summary["validation"]["stopped"] and any("stopped at step 3" in m for m in logs)
    curve = [
        json.loads(line) for line in (tmp_path / "run" / "train" / "policy" / "val.jsonl").read_text().splitlines()
    ]
    assert [r["step"] for r in curve] == [1, 2, 3] and len({r["open_loop_mse"] for r in curve}) == 1


def test_bad_episode_files_are_skipped_and_listed_or_stop_with_strict(tmp_path, tiny):
    """As ``data prepare`` does: a truncated HDF5 among good ones is skipped and listed; --strict stops."""
    import os

    episodes = tmp_path / "episodes"
    for i in range(3):
        write_episode(episodes / f"ep{i}.hdf5", synthetic_episode(8, size=16, seed=i, dim=4))
    bad = episodes / "ep0.hdf5"  # the first file: it is also the one that sizes the policy
    os.truncate(bad, bad.stat().st_size // 2)
    run = tmp_path / "run"
    args = ["train", "policy", "--episodes", str(episodes), "--run-dir", str(run), "--steps", "1"]
    args += tiny.args("train.warmup_steps=0", policy="goal-diffusion")
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert f"skipped ep0: {bad}" in result.output
    data = json.loads((run / "train" / "policy" / "data.json").read_text())
    assert data["files"] == 2 and data["samples"] == 16 and data["bad_episodes"] == 1
    assert data["bad"][0]["episode"] == "ep0" and str(bad) in data["bad"][0]["error"]

    strict = CliRunner().invoke(main, [*args, "--run-dir", str(tmp_path / "strict"), "--strict"])
    assert strict.exit_code == 2 and str(bad) in strict.output and "Traceback" not in strict.output
    assert not (tmp_path / "strict" / "train" / "policy" / "model").exists()

    for i in (1, 2):  # nothing usable: one line saying so
        os.truncate(episodes / f"ep{i}.hdf5", 10)
    none = CliRunner().invoke(main, [*args, "--run-dir", str(tmp_path / "none")])
    assert none.exit_code == 2 and "no usable episode (3 bad" in none.output


def test_damaged_frame_bytes_are_skipped_and_listed(tmp_path, tiny):
    """Frames stored as PNG bytes are decoded only when the dataset loads them: one garbled frame in one
    file skips that file (listed), as a truncated file is, instead of stopping the training."""
    import cv2
    import h5py

    episodes = tmp_path / "episodes"
    for i in range(3):
        write_episode(episodes / f"ep{i}.hdf5", synthetic_episode(8, size=16, seed=i, dim=4))
    for i in range(3):  # re-store every file's frames as one PNG per frame, (T, L) zero-padded bytes
        with h5py.File(episodes / f"ep{i}.hdf5", "r+") as f:
            group = f["observations/images"]
            cam = next(iter(group))
            frames = group[cam][()]
            blobs = [cv2.imencode(".png", fr[..., ::-1])[1].tobytes() for fr in frames]
            if i == 1:
                blobs[3] = b"\x89PNG garbled" + bytes(20)
            width = max(map(len, blobs))
            del group[cam]
            group[cam] = np.stack([np.frombuffer(b.ljust(width, b"\0"), np.uint8) for b in blobs])
    run = tmp_path / "run"
    args = ["train", "policy", "--episodes", str(episodes), "--run-dir", str(run), "--steps", "1"]
    args += tiny.args("train.warmup_steps=0", policy="goal-diffusion")
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "skipped ep1:" in result.output and "frame 3 is not a decodable" in result.output
    data = json.loads((run / "train" / "policy" / "data.json").read_text())
    assert data["files"] == 2 and data["samples"] == 16 and data["bad_episodes"] == 1
    strict = CliRunner().invoke(main, [*args, "--run-dir", str(tmp_path / "strict"), "--strict"])
    assert strict.exit_code == 2 and "frame 3 is not a decodable" in strict.output and "Traceback" not in strict.output
