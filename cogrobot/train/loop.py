"""The generic Trainer: AdamW + linear warm-up, clipping, EMA, bf16 on GPU, DDP, logs and resumable checkpoints.

It knows nothing about video: a :class:`TrainTask` gives it a model, a ``loss(batch) -> scalar``
and a data-loader factory ``loader(epoch, start, rank, world_size)`` whose ``len()`` is the number
of global steps in an epoch (see :mod:`cogrobot.train.data`). The generators use it now and the
goal-conditioned policy will later.

Determinism: before step ``s`` the RNGs (torch, numpy, python) are seeded from ``(seed, s, rank)``,
and the data position is ``(epoch, step in epoch)``, so a run resumed from a checkpoint repeats
exactly the losses of an uninterrupted one. Under ``torchrun`` each rank takes its slice of the
global batch, DDP averages the gradients, and rank 0 alone writes logs, checkpoints and the model.

It writes into a :class:`~cogrobot.rundir.TrainDir`: ``log.jsonl`` (one record per ``log_every`` steps:
step, loss, lr, grad_norm, samples_per_s) and TensorBoard events of the same scalars, resumable
checkpoints (see cogrobot.train.state; the newest ``keep_last`` kept), the final weights (EMA when on)
with config.json as the model (loadable by cogrobot.checkpoint.load), and ``summary.json``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from cogrobot import runtime
from cogrobot.config.train import TrainConfig
from cogrobot.core.errors import ConfigError, DataError
from cogrobot.io import append_jsonl, read_jsonl, staged_dir, write_json, write_text
from cogrobot.rundir import TrainDir
from cogrobot.train import state as ckpt


class LoaderFactory(Protocol):
    def __len__(self) -> int:
        """Global steps in one epoch."""

    def __call__(self, epoch: int, start: int = 0, rank: int = 0, world_size: int = 1) -> Iterable[Any]:
        """This rank's batches of ``epoch`` from global step ``start`` on."""


@dataclass
class Validation:
    """Held-out scoring of a training: ``score(model) -> {metric: value}``, called in eval mode without grad.

    ``metric`` names the value that picks the best step and stops a training that no longer improves.
    """

    score: Callable[[nn.Module], dict[str, float]]
    metric: str
    lower_is_better: bool = True

    def better(self, value: float, best: float | None) -> bool:
        return best is None or (value < best if self.lower_is_better else value > best)


@dataclass
class TrainTask:
    """What the Trainer trains: any ``nn.Module`` with a loss on whatever batches the loader yields."""

    name: str
    model: nn.Module  # trainable parameters (requires_grad) are optimised; the whole state dict is saved
    loss: Callable[[Any], torch.Tensor]  # batch (already on the device) -> scalar loss
    loader: LoaderFactory
    batch_size: int  # global batch size, for samples/s
    validation: Validation | None = None  # scored every train.eval_every steps when given


# ---------------------------------------------------------------------------------------- helpers
def dist_info() -> tuple[int, int, int]:
    """(rank, world_size, local_rank) from the torchrun environment (0, 1, 0 without it)."""
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


def init_distributed() -> tuple[int, int, torch.device]:
    """Join the torchrun process group if there is one (NCCL on GPU, gloo on CPU); return rank, world, device."""
    rank, world, local = dist_info()
    cuda = torch.cuda.is_available()
    device = torch.device("cuda", local) if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if cuda else "gloo")
    return rank, world, device


def to_device(batch: Any, device: torch.device) -> Any:
    """Move every tensor in a (nested) tensor / dataclass / dict / list / tuple batch to ``device``."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if is_dataclass(batch) and not isinstance(batch, type):
        return replace(batch, **{f.name: to_device(getattr(batch, f.name), device) for f in fields(batch)})
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


def seed_step(seed: int, step: int, rank: int) -> None:
    s = (int(seed) * 1_000_003 + int(step) * 101 + int(rank)) % (2**31)
    torch.manual_seed(s)
    np.random.seed(s)
    random.seed(s)


def warmup_lambda(warmup: int) -> Callable[[int], float]:
    """Learning-rate factor of step s (0-based): linear from 1/warmup up to 1 at step warmup-1, then 1."""
    return lambda s: 1.0 if warmup <= 0 else min(1.0, (s + 1) / warmup)


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """Trainable parameters; matrices decay, biases and norm scales (1-d) do not."""
    decay, no_decay = [], []
    for p in model.parameters():
        if p.requires_grad:
            (decay if p.ndim >= 2 else no_decay).append(p)
    if not decay and not no_decay:
        raise ConfigError("the model has no trainable parameters")
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def load_matching(model: nn.Module, weights: dict[str, torch.Tensor], source: str) -> dict[str, int | list[str]]:
    """Copy every tensor of ``weights`` whose name and shape match into ``model``; counts what happened.

    A ``Conv2d`` kernel that only gained input channels (an image encoder given more channels stacked after
    the old ones, e.g. ``goal_flow: channels``) is widened: the old kernel fills the leading channels and the
    new ones start at zero, so the model first computes what the source did (listed in ``widened``). Other
    4-D tensors are not (a transposed convolution's dim 1 is its output channels).
    """
    own = model.state_dict()
    match = {k: v for k, v in weights.items() if k in own and own[k].shape == v.shape}
    widened = []
    for k, v in weights.items():
        mine = own.get(k)
        if k in match or mine is None or v.ndim != 4 or mine.ndim != 4 or not k.endswith(".weight"):
            continue
        if not isinstance(model.get_submodule(k.rsplit(".", 1)[0]), nn.Conv2d):
            continue
        if mine.shape[0] == v.shape[0] and mine.shape[2:] == v.shape[2:] and mine.shape[1] > v.shape[1]:
            wide = torch.zeros_like(mine)
            wide[:, : v.shape[1]] = v.to(mine.dtype)
            match[k] = wide
            widened.append(k)
    if not match:
        raise DataError(f"--init-from {source}: no tensor matches the model (is it a checkpoint of another model?)")
    model.load_state_dict(match, strict=False)
    return {"loaded": len(match), "model_tensors": len(own), "skipped": len(weights) - len(match), "widened": widened}


class EMA:
    """Exponential moving average of the trainable parameters, decay warmed up as min(d, (1+s)/(10+s))."""

    def __init__(self, model: nn.Module, decay: float):
        self.decay = decay
        self.names = [n for n, p in model.named_parameters() if p.requires_grad]
        self.params = dict(model.named_parameters())
        self.shadow = {n: self.params[n].detach().clone().float() for n in self.names}

    @torch.no_grad()
    def update(self, step: int) -> None:
        d = min(self.decay, (1 + step) / (10 + step))
        shadow = [self.shadow[n] for n in self.names]
        torch._foreach_lerp_(shadow, [self.params[n].detach().float() for n in self.names], 1.0 - d)

    def state_dict(self, model: nn.Module) -> dict[str, torch.Tensor]:
        """The model's full state dict with the averaged weights in place of the trained ones."""
        state = dict(model.state_dict())
        for n in self.names:
            state[n] = self.shadow[n].to(state[n].dtype)
        return state

    def load(self, state: dict[str, torch.Tensor]) -> None:
        for n in self.names:
            self.shadow[n].copy_(state[n].float())

    @contextlib.contextmanager
    def applied(self):
        """Within the block the model holds the averaged weights; the trained ones come back after it."""
        with torch.no_grad():
            saved = {n: self.params[n].detach().clone() for n in self.names}
            for n in self.names:
                self.params[n].copy_(self.shadow[n].to(self.params[n].dtype))
        try:
            yield
        finally:
            with torch.no_grad():
                for n in self.names:
                    self.params[n].copy_(saved[n])


class _LossModule(nn.Module):
    """Wraps ``task.loss`` as ``forward`` so DDP sees the call and syncs the gradients of ``task.model``."""

    def __init__(self, model: nn.Module, loss: Callable[[Any], torch.Tensor]):
        super().__init__()
        self.model, self._loss = model, loss

    def forward(self, batch: Any) -> torch.Tensor:
        return self._loss(batch)


# ---------------------------------------------------------------------------------------- trainer
class Trainer:
    """Train ``task`` for ``config.steps`` steps, writing into the training folder ``out_dir`` (rank 0 only)."""

    def __init__(
        self,
        task: TrainTask,
        config: TrainConfig,
        out_dir: str | Path | TrainDir,
        *,
        seed: int = 0,
        resume: bool = False,
        init_from: str | Path | None = None,
        log: Callable[[str], None] = print,
    ):
        self.dir = out_dir if isinstance(out_dir, TrainDir) else TrainDir(out_dir)
        self.task, self.config, self.out_dir, self.seed = task, config, self.dir.root, seed
        self.resume, self.init_from = resume, init_from if init_from is not None else config.init_from
        self.log = log
        self.rank, self.world, self.device = init_distributed()
        if config.batch_size % self.world:
            raise ConfigError(f"train.batch_size {config.batch_size} does not split evenly over {self.world} ranks")
        if config.precision == "bf16" and self.device.type != "cuda":
            raise ConfigError("train.precision bf16 needs a CUDA device; use auto or fp32 on CPU")
        self.bf16 = self.device.type == "cuda" and config.precision in ("auto", "bf16")
        self.is_main = self.rank == 0

    # ------------------------------------------------------------------ writing (rank 0)
    def _jsonl(self, record: dict, path: Path | None = None) -> None:
        append_jsonl(path or self.dir.log_file, record)

    def _truncate_log(self, step: int) -> None:
        """Drop log records past ``step`` (written after the checkpoint a resume starts from)."""
        for path in (self.dir.log_file, self.dir.val_file):
            if path.is_file():
                records, _ = read_jsonl(path)  # a line cut off by the kill is dropped with the rest past step
                write_text(path, "".join(json.dumps(r) + "\n" for r in records if r.get("step", 0) <= step))

    def _export(self, model: nn.Module, ema: EMA | None) -> Path:
        """Write the final weights (EMA when on) as the training's model, atomically (temp folder + exchange)."""
        with staged_dir(self.dir.model) as tmp:  # an eval loading the model meanwhile finds the old one or the new
            ckpt.save_model_weights(model, tmp, state=ema.state_dict(model) if ema else None)
        return self.dir.model

    # ------------------------------------------------------------------ main loop
    def fit(self) -> dict[str, Any]:
        # fp32 also keeps the DiT's CPU bf16 autocast off (cogrobot.runtime.bf16_autocast: on where the CPU has
        # native bf16); auto leaves that decision to the runtime (COGROBOT_PRECISION)
        with runtime.cpu_precision("fp32") if self.config.precision == "fp32" else contextlib.nullcontext():
            return self._fit()

    def _fit(self) -> dict[str, Any]:
        cfg, task = self.config, self.task
        if self.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        model = task.model.to(self.device)
        model.train()
        # fused: one kernel for every parameter's update (about 6x the for-loop on a CPU, same maths)
        opt = torch.optim.AdamW(param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=tuple(cfg.betas), fused=True)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, warmup_lambda(cfg.warmup_steps))
        step, epoch, pos = 0, 0, 0
        self.val = {"best": None, "best_step": None, "since_best": 0, "stopped": False}
        found = ckpt.latest(self.dir.checkpoints) if self.resume else None
        if found is not None:
            data = ckpt.read_checkpoint(found, self.device)
            model.load_state_dict(data["model"])
            opt.load_state_dict(data["optimizer"])
            sched.load_state_dict({**sched.state_dict(), **data["state"]["scheduler"]})
            step, epoch, pos = data["state"]["step"], data["state"]["epoch"], data["state"]["epoch_step"]
            ckpt.set_rng_state(data["state"]["rng"])
            self.val.update(data["state"].get("validation") or {})
            scored_by, now = self.val.get("metric"), task.validation.metric if task.validation else None
            if scored_by and now and scored_by != now:  # a best of one metric cannot be compared with the other
                raise ConfigError(
                    f"[{task.name}] {found} was scored by {scored_by}, this resume by {now}: resume with the same "
                    "validation (e.g. the same --val-sim) or start a new run (--init-from the checkpoint)"
                )
            self.log(f"[{task.name}] resumed from {found} (step {step})")
            if self.val["stopped"]:
                self.log(f"[{task.name}] it had stopped early at step {step}: its held-out metric no longer improved")
        elif self.init_from:
            counts = load_matching(model, ckpt.load_weights_for_init(self.init_from), str(self.init_from))
            wide = counts["widened"]
            note = f" ({', '.join(wide)} widened: the new input channels start at zero)" if wide else ""
            self.log(
                f"[{task.name}] initialised from {self.init_from}: {counts['loaded']}/{counts['model_tensors']} "
                f"tensors loaded{note}"
            )
        elif self.resume:
            self.log(f"[{task.name}] no checkpoint in {self.dir.checkpoints}; starting from step 0")
        if task.validation is not None:
            self.val["metric"] = task.validation.metric  # checkpoints record what their best was scored by
        ema = EMA(model, cfg.ema_decay) if cfg.ema_decay > 0 else None
        if ema is not None and found is not None and data["ema"] is not None:
            ema.load(data["ema"])
        if self.is_main:
            self._truncate_log(step)
        net: nn.Module = _LossModule(model, task.loss)
        if self.world > 1:
            net = torch.nn.parallel.DistributedDataParallel(
                net,
                device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=cfg.find_unused_parameters,
            )
        trainable = [p for p in model.parameters() if p.requires_grad]
        per_epoch = len(task.loader)
        if per_epoch == 0:
            raise DataError(f"[{task.name}] the data loader yields no full global batch of {cfg.batch_size}")
        if pos >= per_epoch:
            epoch, pos = epoch + 1, 0
        batches = iter(task.loader(epoch, pos, self.rank, self.world))
        writer = self._tensorboard(step) if self.is_main else None
        bar = self._progress(step)
        t_start, t_log, steps_since, loss_sum = time.perf_counter(), time.perf_counter(), 0, 0.0
        first_step, last_loss = step, float("nan")
        try:
            while step < cfg.steps and not self.val["stopped"]:
                try:
                    batch = next(batches)
                except StopIteration:
                    epoch, pos = epoch + 1, 0
                    batches = iter(task.loader(epoch, 0, self.rank, self.world))
                    continue
                seed_step(self.seed, step, self.rank)
                batch = to_device(batch, self.device)
                autocast = torch.autocast("cuda", dtype=torch.bfloat16) if self.bf16 else contextlib.nullcontext()
                with autocast:
                    loss = net(batch)
                loss.backward()
                value = loss.detach().float()
                if self.world > 1:  # every rank sees the same mean, so all stop together on a bad one
                    torch.distributed.all_reduce(value)
                    value /= self.world
                last_loss = value.item()
                if not math.isfinite(last_loss):  # before the update: the weights stay as they were
                    raise FloatingPointError(
                        f"[{task.name}] loss is {last_loss} at step {step + 1}; try a lower train.lr or "
                        "train.grad_clip, or --resume from the last checkpoint"
                    )
                lr_used = opt.param_groups[0]["lr"]
                norm = torch.nn.utils.clip_grad_norm_(trainable, cfg.grad_clip if cfg.grad_clip > 0 else math.inf)
                opt.step()
                sched.step()
                opt.zero_grad(set_to_none=True)
                if ema is not None:
                    ema.update(step)
                step, pos = step + 1, pos + 1
                loss_sum, steps_since = loss_sum + last_loss, steps_since + 1
                if step % cfg.log_every == 0 or step == cfg.steps:
                    now = time.perf_counter()
                    rate = steps_since * cfg.batch_size / max(now - t_log, 1e-9)
                    record = {
                        "step": step,
                        "epoch": epoch,
                        "loss": loss_sum / steps_since,
                        "lr": lr_used,
                        "grad_norm": float(norm),
                        "samples_per_s": rate,
                    }
                    if self.is_main:
                        self._jsonl(record)
                        if writer is not None:
                            for key in ("loss", "lr", "grad_norm", "samples_per_s"):
                                writer.add_scalar(f"{task.name}/{key}", record[key], step)
                    if bar is not None:
                        bar.set_postfix(loss=f"{record['loss']:.4f}", samples_s=f"{rate:.1f}")
                    t_log, steps_since, loss_sum = now, 0, 0.0
                if bar is not None:
                    bar.update(1)
                if task.validation is not None and cfg.eval_every and (step % cfg.eval_every == 0 or step == cfg.steps):
                    self._validate(step, model, ema, writer)
                if step % cfg.checkpoint_every == 0 or step == cfg.steps or self.val["stopped"]:
                    self._checkpoint(step, model, opt, sched, ema, epoch, pos)
        finally:
            if bar is not None:
                bar.close()
            if writer is not None:
                writer.close()
        seconds = time.perf_counter() - t_start
        summary = {
            "task": task.name,
            "steps": step,
            "steps_this_run": step - first_step,
            "final_loss": last_loss,
            "seconds": seconds,
            "world_size": self.world,
            "global_batch": cfg.batch_size,
            "samples_per_s": (step - first_step) * cfg.batch_size / max(seconds, 1e-9),
        }
        scored = self.val["best_step"] is not None
        if scored:
            summary["validation"] = {"export": cfg.export, **self.val}  # self.val names its metric
        summary["model_dir"] = str(self.dir.model)
        if self.is_main:
            if not (scored and cfg.export == "best"):  # else the best-scoring weights went out when they scored
                self._export(model, ema)
            write_json(self.dir.summary_file, summary)
        if self.world > 1:
            torch.distributed.barrier()
        return summary

    def _checkpoint(self, step, model, opt, sched, ema, epoch, pos) -> None:
        if self.is_main:
            meta = {
                "epoch": epoch,
                "epoch_step": pos,
                "seed": self.seed,
                "world_size": self.world,
                "task": self.task.name,
                "config": self.config.model_dump(mode="json"),
                "validation": self.val,
            }
            ckpt.write_checkpoint(
                self.dir.checkpoints,
                step,
                model=model,
                optimizer=opt,
                scheduler=sched,
                ema=ema.state_dict(model) if ema else None,
                meta=meta,
                keep_last=self.config.keep_last,
            )
        if self.world > 1:
            torch.distributed.barrier()

    def _validate(self, step: int, model: nn.Module, ema: EMA | None, writer) -> None:
        """Score the model (EMA weights) on held-out data (rank 0), log it, export a new best (``export``
        'best'), decide early stop."""
        v, stop = self.task.validation, torch.zeros(1)
        if self.is_main:
            was_training = model.training
            model.eval()
            with ema.applied() if ema is not None else contextlib.nullcontext(), torch.no_grad():
                scores = {k: float(x) for k, x in v.score(model).items()}
            if v.metric not in scores:
                raise ConfigError(f"[{self.task.name}] validation gave {sorted(scores)}, not its metric '{v.metric}'")
            model.train(was_training)
            self._jsonl({"step": step, **scores}, self.dir.val_file)
            if writer is not None:
                for k, x in scores.items():
                    writer.add_scalar(f"{self.task.name}/val/{k}", x, step)
            if v.better(scores[v.metric], self.val["best"]):
                self.val.update(best=scores[v.metric], best_step=step, since_best=0)
                if self.config.export == "best":
                    self._export(model, ema)
            else:
                self.val["since_best"] += 1
            best = f"best {self.val['best']:.4g} at step {self.val['best_step']}"
            self.log(f"[{self.task.name}] step {step}: held-out {v.metric} {scores[v.metric]:.4g} ({best})")
            stop[0] = float(bool(self.config.patience) and self.val["since_best"] >= self.config.patience)
        if self.world > 1:
            torch.distributed.broadcast(stop, 0)
        if stop.item():
            self.val["stopped"] = True
            n = self.config.patience
            self.log(f"[{self.task.name}] stopped at step {step}: no better {v.metric} in {n} evaluations")

    def _tensorboard(self, step: int):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard is a core dependency, but a trimmed install may lack it
            self.log("tensorboard is not installed (pip install tensorboard); writing log.jsonl only")
            return None
        return SummaryWriter(str(self.dir.tensorboard), purge_step=step + 1 if step else None)

    def _progress(self, step: int):
        if not (self.is_main and self.config.progress):
            return None
        from tqdm.auto import tqdm

        return tqdm(total=self.config.steps, initial=step, desc=self.task.name, unit="step", dynamic_ncols=True)
