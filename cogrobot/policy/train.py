"""``cogrobot train policy``: the run's GoalPolicy on demonstration episodes, through the generic Trainer.

It reads every episode file under ``episodes`` (HDF5, ALOHA layout, e.g. from ``cogrobot sim demos``)
with the run's ``data.camera``, builds the policy with the episodes' action and joint sizes, fits its
action/state normalisers on all of them (saved as buffers with the weights), and trains with the
run's ``train:`` settings (``train.per_task.policy`` overrides them for this task) into
``<run_dir>/train/policy/``: log.jsonl, TensorBoard, resumable checkpoints, ``model/`` (EMA weights
+ config.json, loadable by :func:`cogrobot.checkpoint.load`), ``run.yaml``, ``data.json`` and
``open_loop.json`` (:func:`open_loop_error` of the final weights).
Under ``torchrun`` every rank calls it; rank 0 writes.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from cogrobot.assembler import Assembler
from cogrobot.core.errors import DataError
from cogrobot.io import write_json
from cogrobot.rundir import RunDir, load_policy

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
        pred = policy.predict(
            b.images.to(device), b.state.to(device), goal, generator=torch.Generator().manual_seed(seed)
        )
        err = (policy.action_norm.normalize(pred) - policy.action_norm.normalize(b.actions.to(device))) ** 2
        total, count = total + err.sum().item(), count + err.numel()
    policy.train(was_training)
    return total / count


def build_policy_task(assembler: Assembler, episodes: str | Path):
    """A :class:`~cogrobot.train.loop.TrainTask` for the run's policy on the episode files under ``episodes``."""
    from cogrobot.core.errors import ConfigError
    from cogrobot.data.episodes import list_episodes, read_episode
    from cogrobot.policy.data import PolicyLoaderFactory, dataset_for
    from cogrobot.train.loop import TrainTask

    config = assembler.config
    paths = list_episodes(episodes)
    if not paths:
        raise DataError(f"{episodes}: no episode files (*.hdf5, *.h5)")
    first = read_episode(paths[0], config.data.camera)
    try:
        policy = assembler.policy(first.action.shape[1], first.qpos.shape[1])
    except ConfigError as exc:  # a size mismatch is a property of this file
        raise DataError(f"{paths[0]}: {exc}") from None
    dataset = dataset_for(policy, paths=paths, camera=config.data.camera, seed=config.seed)
    policy.set_normalizer(dataset.stats())
    tcfg = config.train.for_task(TASK)
    loader = PolicyLoaderFactory(dataset, tcfg.batch_size, seed=config.seed, num_workers=tcfg.num_workers)
    return TrainTask(TASK, policy, policy.loss, loader, tcfg.batch_size), dataset, paths


def train_policy(
    assembler: Assembler,
    run: RunDir,
    episodes: str | Path,
    *,
    resume: bool = False,
    init_from: str | Path | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train the run's policy into ``run``'s ``train/policy``; returns the Trainer's summary."""
    from cogrobot.train.loop import Trainer
    from cogrobot.train.tasks import check_resume

    config = assembler.config
    out = run.training(TASK)
    tcfg = config.train.for_task(TASK)
    check_resume(out, tcfg, resume)
    task, dataset, paths = build_policy_task(assembler, episodes)
    trainer = Trainer(task, tcfg, out, seed=config.seed, resume=resume, init_from=init_from, log=log)
    if trainer.is_main:
        out.record(
            config,
            {
                "episodes": str(Path(episodes).resolve()),
                "files": len(paths),
                "samples": len(dataset),
                "camera": config.data.camera,
                "goal_horizon": dataset.goal_horizon if dataset.with_goal else None,
                "normalizer": {k: v.tolist() for k, v in dataset.stats().items()},
            },
        )
    log(
        f"[{TASK}] {config.policy.type}: {len(paths)} episodes, {len(dataset)} samples, "
        f"{sum(p.numel() for p in task.model.parameters()) / 1e6:.1f}M parameters"
    )
    summary = trainer.fit()
    if trainer.is_main:
        final = load_policy(out.model, assembler.registry)  # the exported (EMA) weights, as eval will use them
        summary["open_loop_mse"] = open_loop_error(final, dataset, seed=config.seed)
        log(
            f"[{TASK}] open-loop MSE of sampled chunks (normalised, 32 training samples): "
            f"{summary['open_loop_mse']:.4f}"
        )
        write_json(out.open_loop_file, {"open_loop_mse": summary["open_loop_mse"], "samples": 32})
    return summary
