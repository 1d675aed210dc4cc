"""``cogrobot train policy``: the run's GoalPolicy on demonstration episodes, through the generic Trainer.

It reads every episode file under ``episodes`` (HDF5, ALOHA layout, e.g. from ``cogrobot sim demos``)
with the run's ``data.camera`` (bad files are skipped and listed, ``strict`` stops) and builds the
policy with the episodes' action and joint sizes. The
policy's ``val_fraction`` of the episodes is held out (:func:`split`: ``cogrobot.data.clips.split_episodes``
on the episode names with ``data.seed``, the split ``cogrobot data prepare`` makes); the action/state
normalisers are fitted on the others (saved as buffers with the weights). With held-out episodes and
``train.eval_every``, the Trainer scores the open-loop action error (:func:`open_loop_error`) on
``train.eval_clips`` fixed held-out samples every ``eval_every`` steps (val.jsonl; the best weights
become the model; ``train.patience`` stops a training that no longer improves). Goals come from the
policy's goal source (:class:`cogrobot.policy.data.GoalSource`: real frames, a goal cache, augmentation).
It trains with the run's ``train:`` settings (``train.per_task.policy`` overrides them for this task)
into ``<run_dir>/train/policy/``: log.jsonl, TensorBoard, resumable checkpoints, ``model/`` (EMA
weights + config.json, loadable by :func:`cogrobot.checkpoint.load`), ``run.yaml``, ``data.json``
(episodes, held-out names, goal source) and ``open_loop.json`` (:func:`open_loop_error` of the final
model). Under ``torchrun`` every rank calls it; rank 0 writes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from cogrobot.assembler import Assembler
from cogrobot.core.errors import DataError
from cogrobot.io import write_json
from cogrobot.rundir import RunDir, load_policy

if TYPE_CHECKING:
    from cogrobot.policy.data import PolicyDataset
    from cogrobot.train.loop import Validation

TASK = "policy"


@torch.no_grad()
def open_loop_error(policy, dataset, samples: int = 32, seed: int = 0, batch: int = 16) -> float:
    """Mean squared error, in normalised units, of sampled chunks against the data on ``samples`` fixed samples.

    A falling loss can still give chunks near the data's mean; this checks what ``predict`` returns.
    """
    import numpy as np

    from cogrobot.policy.data import collate

    was_training = policy.training
    policy.eval()
    device = next(policy.parameters()).device
    idx = np.random.default_rng(seed).choice(len(dataset), min(samples, len(dataset)), replace=False)
    total, count = 0.0, 0
    for lo in range(0, len(idx), batch):
        b = collate([dataset[int(i)] for i in idx[lo : lo + batch]])
        goal = b.goal.to(device) if b.goal is not None else None
        images = b.images.to(device) if b.images is not None else None
        extra = {"goal_flow": b.goal_flow.to(device)} if b.goal_flow is not None else {}
        if b.points is not None:
            extra["points"] = b.points.to(device)
        if b.views is not None:
            extra["views"] = b.views.to(device)
        if b.instruction is not None:
            extra["instruction"] = b.instruction
        pred = policy.predict(images, b.state.to(device), goal, generator=torch.Generator().manual_seed(seed), **extra)
        err = (policy.action_norm.normalize(pred) - policy.action_norm.normalize(b.actions.to(device))) ** 2
        total, count = total + err.sum().item(), count + err.numel()
    policy.train(was_training)
    return total / count


@dataclass
class PolicyData:
    """The episodes of a policy training, split: what :func:`build_policy_task` trains and validates on."""

    paths: list[Path]  # every usable episode file
    names: list[str]  # their names (path below the folder, no suffix)
    held_out: list[str]  # names of the held-out episodes
    train: PolicyDataset  # the training episodes' samples (goal augmentation on)
    val: PolicyDataset | None  # the held-out episodes' samples (no augmentation), None without any
    bad: list[dict[str, str]] = field(default_factory=list)  # skipped files: {"episode", "error"}

    def summary(self) -> dict[str, Any]:
        return {
            "files": len(self.paths),
            "train_files": len(self.paths) - len(self.held_out),
            "bad_episodes": len(self.bad),
            "bad": self.bad,
        }


def split(names: list[str], val_fraction: float, seed: int) -> list[str]:
    """The held-out names: ``cogrobot.data.clips.split_episodes``, the split ``cogrobot data prepare`` makes."""
    from cogrobot.data.clips import split_episodes

    if val_fraction <= 0:
        return []
    return [n for n, part in split_episodes(names, val_fraction, seed).items() if part == "val"]


def goals_record(dataset: PolicyDataset) -> dict[str, Any]:
    """How a dataset's goals are made, for data.json (and for ``cogrobot eval`` to match its settings)."""
    g = dataset.goals
    record = {"source": g.kind, "augment": g.augment, "flow": g.flow, "goal_horizon": dataset.goal_horizon}
    if g.cache is not None:
        m = g.cache.manifest
        record.update(
            cache=str(g.cache.root.resolve()),
            cache_key=g.cache.key,
            every=g.cache.every,
            frame_interval=g.cache.frame_interval,
            frames=g.cache.frames,
            planner=m["planner"].get("run"),
            sample_steps=m["sample_steps"],
            real_fraction=g.real_fraction,
            goal_frame=g.fixed_frame,
        )
    return record


def build_policy_task(assembler: Assembler, episodes: str | Path, strict: bool = False):
    """(:class:`~cogrobot.train.loop.TrainTask`, training dataset, episode paths) for the run's policy on the
    episode files under ``episodes``; :func:`build_policy_training` gives the held-out part too."""
    task, data = build_policy_training(assembler, episodes, strict)
    return task, data.train, data.paths


def build_policy_training(assembler: Assembler, episodes: str | Path, strict: bool = False, rollouts=None):
    """(:class:`~cogrobot.train.loop.TrainTask` with its held-out validation when there is one, :class:`PolicyData`).

    Bad episode files are skipped and listed in ``PolicyData.bad`` (:class:`~cogrobot.data.episodes.BadEpisodes`,
    as ``cogrobot data prepare`` does); ``strict`` raises at the first. ``rollouts``: closed-loop validation
    (:class:`cogrobot.control.validation.RolloutValidation`, or anything with its ``metric``, ``check(policy)``
    and ``__call__(policy) -> {metric: value}``): its success rate, higher is better, then picks the best step
    and drives patience, beside the held-out open-loop error when episodes are held out.
    """
    from cogrobot.core.errors import ConfigError
    from cogrobot.data.episodes import BadEpisodes, list_episodes, readable_episodes
    from cogrobot.policy.data import PolicyLoaderFactory, dataset_for
    from cogrobot.policy.goals import episode_names
    from cogrobot.train.loop import TrainTask, Validation

    config = assembler.config
    paths = list_episodes(episodes)
    if not paths:
        raise DataError(f"{episodes}: no episode files (*.hdf5, *.h5)")
    bad = BadEpisodes(strict)
    usable = readable_episodes(paths, episode_names(paths, episodes), config.data.camera, bad)
    if not usable:
        raise bad.none_usable(episodes)
    paths, names, headers = (list(column) for column in zip(*usable))
    first = headers[0]
    try:
        policy = assembler.policy(first.action.shape[1], first.qpos.shape[1])
    except ConfigError as exc:  # a size mismatch is a property of this file
        raise DataError(f"{paths[0]}: {exc}") from None
    held_out = split(names, policy.config.val_fraction, config.data.seed)
    out = set(held_out)
    train_idx = [i for i, n in enumerate(names) if n not in out]
    val_idx = [i for i, n in enumerate(names) if n in out]

    def subset(idx):
        return {"paths": [paths[i] for i in idx], "names": [names[i] for i in idx]}

    camera, seed = config.data.camera, config.seed
    dataset = dataset_for(policy, **subset(train_idx), camera=camera, seed=seed, bad=bad)
    val = None
    if val_idx:  # the same goal source without augmentation, on goals fixed at epoch 0
        val = dataset_for(policy, **subset(val_idx), camera=camera, seed=seed, goals=dataset.goals, bad=bad)
        val = val.view(augment=0.0)
    read = set(dataset.names) | set(val.names if val is not None else ())  # without files whose frames failed
    paths, names = [p for p, n in zip(paths, names) if n in read], [n for n in names if n in read]
    held_out = [n for n in held_out if n in read]
    policy.set_normalizer(dataset.stats())
    tcfg = config.train.for_task(TASK)
    loader = PolicyLoaderFactory(dataset, tcfg.batch_size, seed=config.seed, num_workers=tcfg.num_workers)
    validation = None
    if val is not None:
        validation = Validation(held_out_score(val, tcfg.eval_clips, seed), "open_loop_mse", lower_is_better=True)
    if rollouts is not None:
        rollouts.check(policy)
        validation = Validation(with_rollouts(validation, rollouts), rollouts.metric, lower_is_better=False)
    task = TrainTask(TASK, policy, policy.loss, loader, tcfg.batch_size, validation=validation)
    return task, PolicyData(list(paths), names, held_out, dataset, val, bad.bad)


def with_rollouts(held_out: Validation | None, rollouts) -> Callable:
    """``score(policy)``: the closed-loop rollouts' metric, and the held-out open-loop scores when there are any."""

    def score(policy) -> dict[str, float]:
        return {**(held_out.score(policy) if held_out is not None else {}), **rollouts(policy)}

    return score


def held_out_score(val: PolicyDataset, samples: int, seed: int) -> Callable:
    """``score(policy) -> {open_loop_mse[, open_loop_mse_real_goals]}`` on ``samples`` fixed held-out samples.

    With planner goals the second value scores the same samples with the real future frames as goals.
    """
    real = val.view(kind="real") if val.goals.kind == "planner" else None

    def score(policy) -> dict[str, float]:
        out = {"open_loop_mse": open_loop_error(policy, val, samples=samples, seed=seed)}
        if real is not None:
            out["open_loop_mse_real_goals"] = open_loop_error(policy, real, samples=samples, seed=seed)
        return out

    return score


def train_policy(
    assembler: Assembler,
    run: RunDir,
    episodes: str | Path,
    *,
    resume: bool = False,
    init_from: str | Path | None = None,
    strict: bool = False,
    rollouts=None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train the run's policy into ``run``'s ``train/policy``; returns the Trainer's summary, with the bad
    episode files it skipped (``bad_episodes``, ``bad``; ``strict`` stops at the first instead)."""
    from cogrobot.train.loop import Trainer
    from cogrobot.train.tasks import check_resume

    config = assembler.config
    out = run.training(TASK)
    tcfg = config.train.for_task(TASK)
    check_resume(out, tcfg, resume)
    if rollouts is not None and not tcfg.eval_every:
        from cogrobot.core.errors import ConfigError

        raise ConfigError("closed-loop validation (--val-sim) needs train.eval_every > 0: how often to run it")
    task, data = build_policy_training(assembler, episodes, strict, rollouts)
    dataset, paths = data.train, data.paths
    trainer = Trainer(task, tcfg, out, seed=config.seed, resume=resume, init_from=init_from, log=log)
    if trainer.is_main:
        out.record(
            config,
            {
                "episodes": str(Path(episodes).resolve()),
                **data.summary(),
                "samples": len(dataset),
                "val_samples": len(data.val) if data.val is not None else 0,
                "val_fraction": task.model.config.val_fraction,
                "split_seed": config.data.seed,
                "held_out": data.held_out,
                "camera": config.data.camera,
                "goal_horizon": dataset.goal_horizon if dataset.with_goal else None,
                "goals": goals_record(dataset) if dataset.with_goal else None,
                "point_cloud": vars(dataset.point_cloud) if dataset.point_cloud is not None else None,
                "views": list(dataset.views),
                "normalizer": {k: v.tolist() for k, v in dataset.stats().items()},
            },
        )
    for b in data.bad:
        log(f"[{TASK}] skipped {b['episode']}: {b['error']}")
    held = f", {len(data.held_out)} held out" if data.held_out else ""
    log(
        f"[{TASK}] {config.policy.type}: {len(paths)} episodes{held}, {len(dataset)} samples, "
        f"{sum(p.numel() for p in task.model.parameters()) / 1e6:.1f}M parameters"
    )
    if data.val is not None and not tcfg.eval_every:
        log(f"[{TASK}] train.eval_every is 0: the held-out episodes are scored only at the end")
    summary = trainer.fit()
    summary.update(bad_episodes=len(data.bad), bad=data.bad)
    if trainer.is_main:
        final = load_policy(out.model, assembler.registry)  # the exported (EMA or best) weights, as eval uses them
        summary["open_loop_mse"] = open_loop_error(final, dataset, seed=config.seed)
        record = {"open_loop_mse": summary["open_loop_mse"], "samples": 32}
        log(
            f"[{TASK}] open-loop MSE of sampled chunks (normalised, 32 training samples): "
            f"{summary['open_loop_mse']:.4f}"
        )
        if data.val is not None:
            n = tcfg.eval_clips
            held_out = held_out_score(data.val, n, config.seed)(final)
            summary["held_out"] = held_out
            record.update(held_out=held_out, held_out_samples=min(n, len(data.val)))
            log(f"[{TASK}] held-out open-loop MSE ({min(n, len(data.val))} samples): {held_out['open_loop_mse']:.4f}")
        write_json(out.open_loop_file, record)
    return summary
