"""The four generator trainings, as :class:`~cogrobot.train.loop.TrainTask` objects over a prepared dataset.

==============  ============================================  ===========================  ================
task            learns                                        from                         conditioner
==============  ============================================  ===========================  ================
autoencoder     to reconstruct RGB clips and flow videos      the clip itself              (none)
text-to-flow    the flow video                                first frame, text            none
flow-to-video   the RGB clip                                  first frame, text, GT flow   the run's
sft             the RGB clip                                  first frame, text            none
==============  ============================================  ===========================  ================

The autoencoder is trained once per run/dataset and frozen in the other three (as the paper freezes
CogVideoX's VAE); a generator whose autoencoder comes pretrained (``cogvideox``) skips that task.
Each task trains into the run directory's ``train/<task>/`` (a :class:`~cogrobot.rundir.TrainDir`),
with the resolved run config and the dataset it used beside the model, which ``cogrobot predict`` reads.
The generators come from the run's :class:`~cogrobot.assembler.Assembler`, the one place that wires them.

Text is encoded once per distinct instruction of the dataset (a table indexed by ``instruction_id``).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import Dataset

from cogrobot.assembler import Assembler
from cogrobot.config.data import FLOW_WHEELS
from cogrobot.config.train import TASKS
from cogrobot.core import LatentVideoGenerator, VideoBatch
from cogrobot.core.errors import ConfigError
from cogrobot.rundir import RunDir, TrainDir
from cogrobot.train.data import IndexedLoaderFactory
from cogrobot.train.loop import Trainer, TrainTask


# ---------------------------------------------------------------------------------------- batches
class TextTable:
    """Token embeddings of every instruction of a dataset: ``(N, L, D)`` tokens and ``(N, L)`` mask."""

    def __init__(self, encoder, instructions: list[str]):
        if not instructions:
            raise ConfigError("the dataset lists no instructions")
        self.tokens, self.mask = encoder.encode(list(instructions))


class VideoCollate:
    """Dataset items -> :class:`VideoBatch` for one task (picklable, for DataLoader workers).

    Items of :class:`~cogrobot.train.latents.LatentClips` (pre-encoded latents) become a batch with
    ``latents`` and no pixels; items of a prepared dataset become a pixel batch. ``history``: the batch
    also carries the items' frame history (a generator built with ``history_frames``).
    """

    def __init__(self, task: str, table: TextTable, history: bool = False):
        self.task, self.table, self.history = task, table, history

    def __call__(self, items: list[dict]) -> VideoBatch:
        batch = self._batch(items)
        if self.history:
            batch.history = torch.stack([it["history"] for it in items])
        return batch

    def _batch(self, items: list[dict]) -> VideoBatch:
        ids = torch.tensor([it["instruction_id"] for it in items])
        if "first_frame_latent" in items[0]:
            target = "flow_video" if self.task == "text-to-flow" else "video"
            latents = {
                "video": torch.stack([it[f"{target}_latent"] for it in items]),
                "first_frame": torch.stack([it["first_frame_latent"] for it in items]),
            }
            if self.task == "flow-to-video":
                latents["condition"] = torch.stack([it["flow_video_latent"] for it in items])
            return VideoBatch(None, None, self.table.tokens[ids], self.table.mask[ids], latents=latents)
        video = torch.stack([it["flow_video" if self.task == "text-to-flow" else "video"] for it in items])
        cond = torch.stack([it["flow_video"] for it in items]) if self.task == "flow-to-video" else None
        return VideoBatch(
            first_frame=torch.stack([it["first_frame"] for it in items]),
            video=video,
            text=self.table.tokens[ids],
            text_mask=self.table.mask[ids],
            condition=cond,
        )


class ClipsAndFlows(Dataset):
    """The autoencoder's data: item i < N is RGB clip i, item N + i is flow video i, each (F, 3, H, W)."""

    def __init__(self, clips: Dataset):
        self.clips = clips

    def __len__(self) -> int:
        return 2 * len(self.clips)

    def __getitem__(self, i: int) -> torch.Tensor:
        n = len(self.clips)
        return self.clips[i % n]["video" if i < n else "flow_video"]


def _stack(items: list[torch.Tensor]) -> torch.Tensor:
    return torch.stack(items)


# ---------------------------------------------------------------------------------------- building
def task_generator(task: str, assembler: Assembler, run: RunDir):
    """The generator ``task`` trains (from the assembler), with the run's trained autoencoder loaded.

    The autoencoder's weights end up in the generator's own state dict: the saved model is self-contained.
    """
    gen = assembler.generator(task)
    if task != "autoencoder" and assembler.trains_autoencoder:
        weights = run.autoencoder_weights
        if not weights.is_file():
            raise ConfigError(
                f"{weights}: no trained autoencoder for generator '{assembler.config.generator.type}'; "
                "run 'cogrobot train autoencoder' with this run directory first"
            )
        gen.load_autoencoder(weights)
    return gen


def build_task(task: str, assembler: Assembler, run: RunDir, data_dir: str | Path) -> TrainTask:
    """A :class:`TrainTask` for ``task`` on the ``train`` split of the prepared dataset ``data_dir``."""
    from cogrobot.data.dataset import PreparedDataset
    from cogrobot.data.store import read_manifest, require_history

    config = assembler.config
    if task not in TASKS:
        raise ConfigError(f"unknown training task '{task}'; valid tasks: {', '.join(TASKS)}")
    tcfg = config.train.for_task(task)
    clips = PreparedDataset(data_dir, "train")
    if task == "autoencoder":
        if not assembler.trains_autoencoder:
            raise ConfigError(
                f"generator '{config.generator.type}' comes with a pretrained autoencoder; "
                "skip 'cogrobot train autoencoder'"
            )
        gen = task_generator(task, assembler, run)
        gen.freeze_autoencoder(False)
        ae = gen.autoencoder
        loader = IndexedLoaderFactory(
            ClipsAndFlows(clips), tcfg.batch_size, seed=config.seed, collate=_stack, num_workers=tcfg.num_workers
        )
        return TrainTask(task, ae, ae.loss, loader, tcfg.batch_size, _validation(task, tcfg, data_dir, None, config))
    encoder = assembler.text_encoder()
    gen = task_generator(task, assembler, run)
    what = f"generator '{config.generator.type}' ({task}, data.history_frames)"
    require_history(data_dir, read_manifest(data_dir), gen.history_frames, config.data.interval, what)
    f, h, w = gen.video_shape
    item = clips[0]
    if tuple(item["video"].shape) != (f, 3, h, w):
        raise ConfigError(
            f"{data_dir}: clips are {tuple(item['video'].shape)} but generator "
            f"'{config.generator.type}' is configured for ({f}, 3, {h}, {w}); set generator.frames/"
            "height/width to match data.num_frames/size"
        )
    table = TextTable(encoder, clips.instructions)
    collate = VideoCollate(task, table, history=gen.history_frames > 0)
    items = clips
    if tcfg.cache_latents and isinstance(gen, LatentVideoGenerator) and gen.autoencoder_frozen:
        items = _latent_clips(task, gen, clips, data_dir, run, progress=tcfg.progress)
    loader = IndexedLoaderFactory(
        items, tcfg.batch_size, seed=config.seed, collate=collate, num_workers=tcfg.num_workers
    )
    return TrainTask(task, gen, gen.loss, loader, tcfg.batch_size, _validation(task, tcfg, data_dir, table, config))


def _validation(task: str, tcfg, data_dir, table, config):
    """The task's held-out score (see :mod:`cogrobot.train.validation`) when ``train.eval_every`` asks for one."""
    from cogrobot.data.dataset import PreparedDataset
    from cogrobot.train.validation import generator_validation, validation_static_px, validation_steps

    if not tcfg.eval_every:
        return None
    val = PreparedDataset(data_dir, "val")
    steps, static_px = validation_steps(task, config.sampling), validation_static_px(task, config.sampling)
    return generator_validation(task, val, table, tcfg.eval_clips, config.seed, steps, static_px)


def _latent_clips(task: str, gen, clips, data_dir, run: RunDir, progress: bool = True) -> Dataset:
    """The split as pre-encoded latents; under torchrun rank 0 encodes while the others wait, then all read."""
    from cogrobot.data.store import read_manifest
    from cogrobot.train.latents import TASK_KINDS, LatentClips, cached_latents
    from cogrobot.train.loop import dist_info, init_distributed

    content_hash = read_manifest(data_dir).get("content_hash") or ""
    kw = dict(cache_root=run.latent_cache, content_hash=content_hash, split="train", progress=progress)
    rank, world, _ = dist_info()
    if world > 1:
        init_distributed()
        if rank == 0:
            latents = cached_latents(gen, clips, TASK_KINDS[task], **kw)
        torch.distributed.barrier()
        if rank != 0:
            latents = cached_latents(gen, clips, TASK_KINDS[task], log=lambda _: None, **kw)
    else:
        latents = cached_latents(gen, clips, TASK_KINDS[task], **kw)
    return LatentClips(clips, latents, history=gen.history_frames > 0)


# ---------------------------------------------------------------------------------------- entry points
def train(
    task: str,
    assembler: Assembler,
    run: RunDir,
    data_dir: str | Path,
    *,
    resume: bool = False,
    init_from: str | Path | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train ``task`` of ``assembler``'s run config into ``run``'s ``train/<task>``; returns the trainer's summary.

    ``resume`` continues from the newest checkpoint there (same losses as an uninterrupted run);
    ``init_from`` (or ``train.init_from``) starts from another run's weights instead of random ones.
    Works the same under ``torchrun`` (every rank calls it; rank 0 writes).
    """
    from cogrobot.data.store import FlowNormalizer, read_manifest

    config = assembler.config
    out = run.training(task)
    tcfg = config.train.for_task(task)
    check_resume(out, tcfg, resume)
    manifest = read_manifest(data_dir)
    normalizer = FlowNormalizer.from_dict(manifest["normalizer"], f"{Path(data_dir) / 'manifest.json'}")
    if normalizer.wheel != config.data.flow_wheel:
        raise ConfigError(
            f"data.flow_wheel is '{config.data.flow_wheel}' but {data_dir} was prepared with the '{normalizer.wheel}' "
            f"colour wheel; valid: {', '.join(FLOW_WHEELS)}: set data.flow_wheel to match, or prepare the data again"
        )
    built = build_task(task, assembler, run, data_dir)
    trainer = Trainer(built, tcfg, out, seed=config.seed, resume=resume, init_from=init_from, log=log)
    if trainer.is_main:
        out.record(
            config,
            {
                "data_dir": str(Path(data_dir).resolve()),
                "normalizer": normalizer.to_dict(),  # with its wheel, so decoding uses the same one
                "content_hash": manifest.get("content_hash"),
                "instructions": manifest["instructions"],
            },
        )
    return trainer.fit()


def check_resume(out: TrainDir, tcfg, resume: bool) -> None:
    """Refuse to mix runs: no resume over a different batch size, no fresh start over existing checkpoints."""
    from cogrobot.train.state import latest

    found = latest(out.checkpoints)
    if found is None:
        return
    if not resume:
        raise ConfigError(
            f"{out.root} already holds checkpoints (newest {found.name}); pass --resume to continue it "
            "or use another --run-dir"
        )
    old = json.loads((found / "state.json").read_text()).get("config", {})
    if old.get("batch_size") != tcfg.batch_size:
        raise ConfigError(
            f"{found}: was trained with train.batch_size {old.get('batch_size')}, now "
            f"{tcfg.batch_size}; a resume needs the same global batch"
        )
