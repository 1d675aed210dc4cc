"""The generic Trainer on a toy regression task: schedule, clipping, EMA, checkpoints, resume, init-from.

Run as a script (``python tests/test_train_loop.py OUT [--resume] [--steps N] [--slow S] [--exact]``) it
trains the toy task once; the SIGKILL and torchrun tests start it in subprocesses.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from torch import nn

from cogrobot import runtime
from cogrobot.config.train import TrainConfig
from cogrobot.core.errors import ConfigError
from cogrobot.train.data import IndexedLoaderFactory, ShardedBatchSampler
from cogrobot.train.loop import Trainer, TrainTask, Validation, load_matching
from cogrobot.train.state import flatten, list_checkpoints, read_checkpoint, unflatten

HERE = Path(__file__).resolve()


class Toy(nn.Module):
    """(B, 8) -> (B, 1) MLP; ``noisy`` adds input noise and dropout so the loss draws random numbers."""

    def __init__(self, noisy: bool = True):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(8, 32), nn.Tanh(), nn.Dropout(0.1 if noisy else 0.0), nn.Linear(32, 1))
        self.noisy = noisy

    def loss(self, batch: dict) -> torch.Tensor:
        x = batch["x"] + (0.05 * torch.randn_like(batch["x"]) if self.noisy else 0)
        return nn.functional.mse_loss(self.net(x), batch["y"])


def toy_data(n: int = 96) -> list[dict]:
    g = torch.Generator().manual_seed(123)
    x = torch.randn(n, 8, generator=g)
    y = torch.sin(x[:, :1]) + 0.5 * x[:, 1:2]
    return [{"x": x[i], "y": y[i]} for i in range(n)]


def toy_task(batch_size: int = 8, noisy: bool = True, slow: float = 0.0) -> TrainTask:
    torch.manual_seed(0)
    model = Toy(noisy)
    data = toy_data()
    if slow:
        data = _Slow(data, slow / batch_size)
    return TrainTask("toy", model, model.loss, IndexedLoaderFactory(data, batch_size, seed=7), batch_size)


class _Slow(list):
    """A dataset that takes ``delay`` seconds a sample, so a subprocess can be killed mid-run."""

    def __init__(self, items, delay):
        super().__init__(items)
        self.delay = delay

    def __getitem__(self, i):
        time.sleep(self.delay)
        return super().__getitem__(i)


def toy_config(**kw) -> TrainConfig:
    base = dict(
        steps=30,
        batch_size=8,
        lr=1e-2,
        warmup_steps=5,
        log_every=1,
        checkpoint_every=10,
        keep_last=2,
        ema_decay=0.9,
        progress=False,
    )
    return TrainConfig(**{**base, **kw})


def losses(out: Path) -> dict[int, float]:
    rows = [json.loads(ln) for ln in (out / "log.jsonl").read_text().splitlines() if ln.strip()]
    return {r["step"]: r["loss"] for r in rows}


# ---------------------------------------------------------------------------------------- unit checks
def test_flatten_roundtrip_optimizer_state():
    model = Toy()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, betas=(0.8, 0.9))
    model.loss(toy_data(4)[0] | {"x": torch.randn(4, 8), "y": torch.randn(4, 1)}).backward()
    opt.step()
    tensors, skeleton = flatten(opt.state_dict())
    json.dumps(skeleton)  # the skeleton is plain JSON
    back = unflatten(json.loads(json.dumps(skeleton)), tensors)
    assert back["param_groups"][0]["betas"] == (0.8, 0.9)
    assert set(back["state"]) == set(opt.state_dict()["state"])
    assert torch.equal(back["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])


def test_sharded_batches_split_the_global_batch():
    one = list(ShardedBatchSampler(50, 8, seed=1, epoch=3))
    r0 = list(ShardedBatchSampler(50, 8, seed=1, epoch=3, rank=0, world_size=2))
    r1 = list(ShardedBatchSampler(50, 8, seed=1, epoch=3, rank=1, world_size=2))
    assert len(one) == 6  # 50 // 8, last partial batch dropped
    assert [a + b for a, b in zip(r0, r1)] == one
    assert list(ShardedBatchSampler(50, 8, seed=1, epoch=3, start=4)) == one[4:]
    assert list(ShardedBatchSampler(50, 8, seed=1, epoch=4)) != one


def test_trainer_learns_schedules_and_keeps_last_checkpoints(tmp_path):
    out = tmp_path / "toy"
    summary = Trainer(toy_task(), toy_config(), out, seed=3).fit()
    curve = losses(out)
    assert sorted(curve) == list(range(1, 31))
    assert sum(list(curve.values())[-5:]) < sum(list(curve.values())[:5])  # it learns
    rows = [json.loads(ln) for ln in (out / "log.jsonl").read_text().splitlines()]
    assert [r["lr"] for r in rows[:5]] == pytest.approx([1e-2 * k / 5 for k in range(1, 6)])  # linear warm-up
    assert rows[-1]["lr"] == pytest.approx(1e-2)
    assert [p.name for p in list_checkpoints(out / "checkpoints")] == ["step-00000020", "step-00000030"]
    ck = read_checkpoint(out / "checkpoints" / "step-00000030")
    assert ck["state"]["step"] == 30 and ck["ema"] is not None
    final = load_file(str(out / "model" / "model.safetensors"))  # EMA weights, not the last trained ones
    assert torch.equal(final["net.0.weight"], ck["ema"]["net.0.weight"])
    assert not torch.equal(final["net.0.weight"], ck["model"]["net.0.weight"])
    assert summary["steps"] == 30 and (out / "tb").is_dir()
    assert not any(p.name.startswith(".") for p in (out / "checkpoints").iterdir())
    from cogrobot.io import FILE_MODE

    modes = {f.relative_to(out).as_posix(): stat.S_IMODE(f.stat().st_mode) for f in out.rglob("*") if f.is_file()}
    assert any(k.endswith(".safetensors") for k in modes) and set(modes.values()) == {FILE_MODE}, modes


def test_grad_clip_bounds_the_update(tmp_path):
    task = toy_task()
    before = {k: v.clone() for k, v in task.model.state_dict().items()}
    Trainer(
        task,
        toy_config(steps=1, warmup_steps=0, lr=1.0, grad_clip=1e-6, ema_decay=0.0, weight_decay=0.0),
        tmp_path,
        seed=0,
    ).fit()
    # Adam normalises the step size, so instead check clipping through the first moment: |m| = 0.1 * |g_clipped|
    ck = read_checkpoint(tmp_path / "checkpoints" / "step-00000001")
    total = torch.sqrt(sum((s["exp_avg"] / 0.1).pow(2).sum() for s in ck["optimizer"]["state"].values()))
    assert total.item() == pytest.approx(1e-6, rel=1e-3)
    assert any(not torch.equal(before[k], v) for k, v in task.model.state_dict().items())


def test_resume_in_process_continues_the_same_curve(tmp_path):
    full = tmp_path / "full"
    Trainer(toy_task(), toy_config(), full, seed=3).fit()
    part = tmp_path / "part"
    Trainer(toy_task(), toy_config(steps=20), part, seed=3).fit()
    Trainer(toy_task(), toy_config(), part, seed=3, resume=True).fit()
    assert losses(part) == losses(full)


def validated_task(scores: list[float] | None = None) -> TrainTask:
    """The toy task scored on held-out points (MSE), or with a scripted sequence of ``scores``."""
    task = toy_task()
    held_out = toy_data(120)[96:]
    x, y = torch.stack([d["x"] for d in held_out]), torch.stack([d["y"] for d in held_out])
    calls = []

    def score(model):
        calls.append(model.training)
        mse = float(nn.functional.mse_loss(model.net(x), y))
        return {"mse": scores[len(calls) - 1] if scores else mse, "other": 1.0}

    task.validation = Validation(score, "mse")
    task.calls = calls
    return task


def val_rows(out: Path) -> list[dict]:
    return [json.loads(ln) for ln in (out / "val.jsonl").read_text().splitlines()]


def test_validation_scores_ema_weights_keeps_the_best_and_stops(tmp_path):
    task = validated_task(scores=[3.0, 1.0, 2.0, 2.5, 0.5, 0.1])
    summary = Trainer(task, toy_config(eval_every=5, patience=2, checkpoint_every=100), tmp_path, seed=3).fit()
    # scored at steps 5, 10, 15, 20 in eval mode; 15 and 20 did not beat 10 twice in a row: stopped at 20
    assert [r["step"] for r in val_rows(tmp_path)] == [5, 10, 15, 20] and task.calls == [False] * 4
    assert summary["steps"] == 20 and summary["validation"]["best_step"] == 10 and summary["validation"]["stopped"]
    assert task.model.training  # back in train mode after scoring
    # the exported model holds the EMA weights of step 10: the same as a plain 10-step run exports
    plain = tmp_path / "plain"
    Trainer(toy_task(), toy_config(steps=10, checkpoint_every=100), plain, seed=3).fit()
    a, b = (
        load_file(str(tmp_path / "model" / "model.safetensors")),
        load_file(str(plain / "model" / "model.safetensors")),
    )
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # the losses are those of the same run without validation (scoring swaps the EMA weights in and back)
    assert {k: v for k, v in losses(tmp_path).items() if k <= 10} == losses(plain)
    # a resume of a stopped training trains no further
    again = Trainer(validated_task(), toy_config(eval_every=5, patience=2, checkpoint_every=100), tmp_path, resume=True)
    assert again.fit()["steps_this_run"] == 0


def test_export_last_keeps_the_final_weights_not_the_best_scoring(tmp_path):
    """train.export 'last': the scores are logged and patience still stops, but the model is the final step's
    (a held-out action error need not track closed-loop success), the same weights a plain run of as many
    steps exports."""
    task = validated_task(scores=[3.0, 1.0, 2.0, 2.5, 0.5, 0.1])
    cfg = toy_config(eval_every=5, patience=2, checkpoint_every=100, export="last")
    summary = Trainer(task, cfg, tmp_path, seed=3).fit()
    assert summary["steps"] == 20 and summary["validation"]["best_step"] == 10
    assert summary["validation"]["export"] == "last" and summary["model_dir"] == str(tmp_path / "model")
    plain = tmp_path / "plain"
    Trainer(toy_task(), toy_config(steps=20, checkpoint_every=100), plain, seed=3).fit()
    a, b = (load_file(str(d / "model" / "model.safetensors")) for d in (tmp_path, plain))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="export"):
        toy_config(export="latest")


def test_validation_survives_a_resume(tmp_path):
    full = tmp_path / "full"
    Trainer(validated_task(), toy_config(eval_every=5), full, seed=3).fit()
    part = tmp_path / "part"
    Trainer(validated_task(), toy_config(steps=20, eval_every=5), part, seed=3).fit()
    Trainer(validated_task(), toy_config(eval_every=5), part, seed=3, resume=True).fit()
    assert val_rows(part) == val_rows(full) and losses(part) == losses(full)
    assert read_checkpoint(list_checkpoints(part / "checkpoints")[-1])["state"]["validation"]["best_step"] is not None


def test_curves_show_each_training_where_it_stands_through_links_and_once(tmp_path):
    """`cogrobot train curves`: per evaluation the scores and the mean training loss since the evaluation before,
    the best step in bold; a training that stopped early, one killed mid-way (no summary) and one reached through
    a run's link to it are each shown once; a folder without held-out scores is a one-line error."""
    from click.testing import CliRunner

    from cogrobot.cli import main

    stopped, killed = tmp_path / "abl/cache/a/train/toy", tmp_path / "abl/runs/b/train/toy"
    Trainer(validated_task([3.0, 1.0, 2.0, 2.5]), toy_config(eval_every=5, patience=2), stopped, seed=3).fit()
    Trainer(validated_task(), toy_config(steps=20, eval_every=5), killed, seed=3).fit()
    (killed / "summary.json").unlink()  # as a training killed after its step-20 checkpoint leaves it
    (tmp_path / "abl/runs/a/train").mkdir(parents=True)
    (tmp_path / "abl/runs/a/train/toy").symlink_to(stopped)  # a run's link to a shared training
    r = CliRunner().invoke(main, ["train", "curves", str(tmp_path / "abl/runs"), str(tmp_path / "abl")])
    assert r.exit_code == 0, r.output
    assert r.output.count("(toy): best mse") == 2, r.output  # the linked training once, under the run's path
    head = f"{tmp_path}/abl/runs/a/train/toy (toy): best mse 1 at step 10; stopped early at step 20: no better mse in 2"
    assert head in r.output, r.output
    assert "newest checkpoint at step 20" in r.output and "unfinished" in r.output
    loss = losses(stopped)
    mean = sum(v for k, v in loss.items() if 5 < k <= 10) / 5
    assert f"| **10** | **{mean:.4g}** | **1** | **1** |" in r.output, r.output  # steps 6-10's mean loss, bold
    assert "| 15 | " in r.output and "| **15**" not in r.output
    r = CliRunner().invoke(main, ["train", "curves", str(tmp_path / "abl/runs"), "--json"])
    got = json.loads(r.output)
    assert [c["status"] for c in got] == ["stopped", "unfinished"], got
    assert [x["step"] for x in got[0]["rows"]] == [5, 10, 15, 20], got
    (tmp_path / "empty").mkdir()
    r = CliRunner().invoke(main, ["train", "curves", str(tmp_path / "empty")])
    assert r.exit_code != 0 and "no training with held-out scores (train/<task>/val.jsonl) there" in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1, r.output


def test_a_resume_scored_by_another_metric_is_refused(tmp_path):
    """A best of one metric (an open-loop error) cannot be compared with another (a rollout success rate)."""
    Trainer(validated_task(), toy_config(steps=10, eval_every=5), tmp_path, seed=3).fit()
    other = validated_task()
    other.validation = Validation(other.validation.score, "other", lower_is_better=False)
    with pytest.raises(ConfigError, match="was scored by mse, this resume by other"):
        Trainer(other, toy_config(eval_every=5), tmp_path, seed=3, resume=True).fit()
    Trainer(validated_task(), toy_config(eval_every=5), tmp_path, seed=3, resume=True).fit()  # the same: resumes


def test_init_from_starts_from_another_runs_weights(tmp_path):
    first = tmp_path / "stage1"
    Trainer(toy_task(), toy_config(steps=10, ema_decay=0.0), first, seed=3).fit()
    task = toy_task()
    Trainer(
        task, toy_config(steps=1, lr=1e-12, warmup_steps=0, ema_decay=0.0), tmp_path / "stage2", seed=3, init_from=first
    ).fit()
    w = load_file(str(first / "model" / "model.safetensors"))
    assert torch.allclose(task.model.state_dict()["net.0.weight"], w["net.0.weight"], atol=1e-9)


def test_init_from_widens_a_convolution_that_gained_input_channels():
    """goal_flow 'channels' stacks 3 flow channels after the goal's: the old stem kernel keeps the goal's, the new
    ones start at zero, so the widened model computes what the source did; other shape changes are skipped."""
    torch.manual_seed(0)
    src = nn.Sequential(nn.Conv2d(3, 4, 3), nn.Flatten(), nn.Linear(4 * 6 * 6, 2))
    dst = nn.Sequential(nn.Conv2d(6, 4, 3), nn.Flatten(), nn.Linear(4 * 6 * 6, 2))
    narrow = nn.Sequential(nn.Conv2d(3, 4, 3), nn.Flatten(), nn.Linear(4 * 6 * 6 + 1, 2))
    counts = load_matching(dst, src.state_dict(), "src")
    assert counts["widened"] == ["0.weight"] and counts["loaded"] == 4 and counts["skipped"] == 0
    x = torch.randn(2, 3, 8, 8)
    assert torch.equal(dst[0].weight[:, 3:], torch.zeros(4, 3, 3, 3))
    assert torch.allclose(dst(torch.cat([x, torch.randn_like(x)], 1)), src(x), atol=1e-6)  # new channels ignored
    counts = load_matching(narrow, src.state_dict(), "src")  # a Linear that gained inputs is not guessed at
    assert counts["widened"] == [] and counts["skipped"] == 1
    up = nn.Sequential(nn.Conv2d(2, 4, 1), nn.ConvTranspose2d(4, 3, 3))
    wider = nn.Sequential(nn.Conv2d(2, 4, 1), nn.ConvTranspose2d(4, 6, 3))  # its kernel's dim 1: output channels
    assert load_matching(wider, up.state_dict(), "src")["widened"] == []


def test_non_finite_loss_stops_before_the_update(tmp_path):
    task = toy_task(noisy=False)
    task.loss = lambda batch: task.model.loss(batch) * (float("nan") if batch["x"].sum() > -1e9 else 1.0)
    before = {k: v.clone() for k, v in task.model.state_dict().items()}
    with pytest.raises(FloatingPointError, match="loss is nan at step 1"):
        Trainer(task, toy_config(), tmp_path, seed=0).fit()
    assert all(torch.equal(before[k], v) for k, v in task.model.state_dict().items())


def test_per_task_overrides_and_bad_fields():
    cfg = TrainConfig(per_task={"autoencoder": {"steps": 7}})
    assert cfg.for_task("autoencoder").steps == 7 and cfg.for_task("sft").steps == cfg.steps
    assert cfg.for_task("autoencoder").lr == 5e-4  # the built-in autoencoder defaults survive an override
    assert TrainConfig(per_task={"sft": {"lr": 1.0}}).for_task("autoencoder").ema_decay == 0.0
    with pytest.raises(ValueError, match="per_task.sft has no field 'stpes'"):
        TrainConfig(per_task={"sft": {"stpes": 3}})


# ---------------------------------------------------------------------------------------- subprocesses
def _script(out: Path, *args: str) -> list[str]:
    return [sys.executable, str(HERE), str(out), *args]


def _env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(HERE.parents[1])}


def test_sigkill_then_resume_gives_the_same_losses(tmp_path):
    ref = tmp_path / "ref"
    subprocess.run(_script(ref), check=True, env=_env(), timeout=120)
    run = tmp_path / "killed"
    proc = subprocess.Popen(_script(run, "--slow", "0.15"), env=_env())
    deadline = time.time() + 120
    while time.time() < deadline and not (run / "checkpoints" / "step-00000010").is_dir():
        time.sleep(0.05)
    time.sleep(0.5)  # a few steps past the checkpoint, which the resumed run must redo
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert max(losses(run)) < 30
    subprocess.run(_script(run, "--resume"), check=True, env=_env(), timeout=120)
    assert losses(run) == losses(ref)


@pytest.mark.skipif(not torch.distributed.is_available(), reason="torch.distributed missing")
def test_torchrun_two_processes_match_one_process(tmp_path):
    """Same global batch of 8 (2 x 4): losses agree within 1e-5 (float reduction order only)."""
    one = tmp_path / "one"
    Trainer(toy_task(noisy=False), toy_config(steps=12), one, seed=3).fit()
    two = tmp_path / "two"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        str(HERE),
        str(two),
        "--exact",
        "--steps",
        "12",
    ]
    subprocess.run(cmd, check=True, env=_env(), timeout=180)
    a, b = losses(one), losses(two)
    assert sorted(a) == sorted(b) == list(range(1, 13))
    for step in a:
        assert b[step] == pytest.approx(a[step], rel=1e-5, abs=1e-6)
    wa = load_file(str(one / "model" / "model.safetensors"))
    wb = load_file(str(two / "model" / "model.safetensors"))
    assert all(torch.allclose(wa[k], wb[k], atol=1e-5) for k in wa)
    assert sorted(p.name for p in two.iterdir() if p.name.startswith(".")) == []


@pytest.mark.parametrize(("precision", "expected"), [("fp32", False), ("auto", True)])
def test_fp32_training_keeps_the_cpu_bf16_autocast_off(tmp_path, monkeypatch, precision, expected):
    """``train.precision: fp32`` holds for the DiT's CPU autocast too (on where the CPU has native bf16, here
    forced by COGROBOT_PRECISION=bf16); ``auto`` leaves it to the runtime; the variable is put back after."""
    monkeypatch.setenv(runtime.PRECISION_ENV, "bf16")
    seen = []
    task = toy_task()
    inner = task.loss

    def loss(batch):
        seen.append(runtime.bf16_autocast())
        return inner(batch)

    task = TrainTask(task.name, task.model, loss, task.loader, task.batch_size)
    Trainer(task, toy_config(steps=3, precision=precision), tmp_path / "run", log=lambda m: None).fit()
    assert seen and set(seen) == {expected}
    assert os.environ[runtime.PRECISION_ENV] == "bf16"


def _main(argv: list[str]) -> None:
    import argparse

    p = argparse.ArgumentParser()
    p.add_argument("out")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--slow", type=float, default=0.0)
    p.add_argument("--exact", action="store_true", help="no random numbers in the loss (for the DDP comparison)")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    Trainer(toy_task(noisy=not a.exact, slow=a.slow), toy_config(steps=a.steps), a.out, seed=3, resume=a.resume).fit()


if __name__ == "__main__":
    _main(sys.argv[1:])
