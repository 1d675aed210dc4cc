"""``cogrobot train autoencoder | text-to-flow | flow-to-video | sft | policy | export | curves | prune``.

Every subcommand takes the run config options (``--config``, ``--generator``, ``--set train.lr=...``),
its data (``--data`` prepared clips, or ``--episodes`` for the policy) and the run directory; it trains
into the run's ``train/<task>/``. The same command under ``torchrun --nproc_per_node N`` trains with DDP.
Import-light (click only): a command loads torch and the training code when it runs.
"""

from __future__ import annotations

import json

import click

from cogrobot.cli.common import config_options
from cogrobot.config.train import TASKS


@click.group()
def train():
    """Train the run's autoencoder and generators on a prepared dataset."""


def _run_options(fn):
    fn = click.option("--steps", type=int, default=None, help="Shortcut for --set train.per_task.<task>.steps=N.")(fn)
    fn = click.option(
        "--init-from",
        type=click.Path(exists=True),
        default=None,
        help="Start from this checkpoint / training folder / model folder's weights (two-stage fine-tuning).",
    )(fn)
    fn = click.option(
        "--resume", is_flag=True, help="Continue from the newest checkpoint of this task (same loss curve)."
    )(fn)
    return click.option(
        "--run-dir",
        type=click.Path(file_okay=False),
        default=None,
        help="Run directory (default: <output_dir>/<name>).",
    )(fn)


def _prepare(config, task: str, run_dir, steps):
    """The run's assembler (``--steps`` applied to ``task``) and run directory."""
    from pathlib import Path

    from cogrobot.assembler import Assembler
    from cogrobot.registry import get_registry
    from cogrobot.rundir import RunDir

    if steps is not None:
        per_task = {**config.train.per_task, task: {**config.train.per_task.get(task, {}), "steps": steps}}
        config = config.model_copy(update={"train": config.train.model_copy(update={"per_task": per_task})})
    return Assembler(config, get_registry()), RunDir(run_dir or Path(config.output_dir) / config.name)


def _report(result) -> None:
    from cogrobot.train.loop import dist_info

    if dist_info()[0] == 0:
        click.echo(json.dumps(result, indent=1, default=str))


def _task_command(task: str, summary: str):
    @train.command(task, help=summary)
    @config_options
    @click.option(
        "--data",
        "data_dir",
        required=True,
        type=click.Path(file_okay=False, exists=True),
        help="Prepared dataset folder (from 'cogrobot data prepare').",
    )
    @_run_options
    def command(config, data_dir, run_dir, resume, init_from, steps):
        from cogrobot.train.tasks import train as run_training

        assembler, run = _prepare(config, task, run_dir, steps)
        _report(run_training(task, assembler, run, data_dir, resume=resume, init_from=init_from, log=click.echo))

    return command


_SUMMARIES = {
    "autoencoder": "Train the video autoencoder on RGB clips and flow videos (once per dataset; frozen afterwards).",
    "text-to-flow": "Train the text-to-flow generator: flow video from (first frame, text).",
    "flow-to-video": "Train the flow-to-video generator: RGB clip from (first frame, text, flow video).",
    "sft": "Train the SFT baseline: RGB clip from (first frame, text), no flow.",
}
for _task in TASKS:
    _task_command(_task, _SUMMARIES[_task])


@train.command("policy")
@config_options
@click.option(
    "--episodes",
    required=True,
    type=click.Path(exists=True),
    help="Episode file or folder of HDF5 episodes (e.g. from 'cogrobot sim demos').",
)
@click.option("--strict", is_flag=True, help="Stop at the first bad episode file instead of skipping it.")
@click.option(
    "--val-sim",
    default=None,
    metavar="NAME",
    help="Closed-loop validation: every train.eval_every steps run --val-rollouts episodes in this simulator; "
    "their success rate picks the exported weights and drives train.patience (seeds from 200000 on, apart "
    "from demo and eval seeds).",
)
@click.option("--val-set", "val_sets", multiple=True, metavar="KEY=VALUE", help="Its config, e.g. task=transfer-cube.")
@click.option("--val-rollouts", default=10, show_default=True, type=click.IntRange(1), help="Episodes per validation.")
@click.option("--val-max-steps", default=200, show_default=True, type=click.IntRange(1), help="Steps per episode.")
@click.option(
    "--val-planner",
    default="oracle",
    show_default=True,
    metavar="RUN|oracle",
    help="Goals for a goal-conditioned policy: 'oracle' (the expert's future frames) or a video run.",
)
@click.option(
    "--val-replan-every", default=8, show_default=True, type=click.IntRange(1), help="Control steps between plans."
)
@_run_options
def policy(
    config,
    episodes,
    strict,
    val_sim,
    val_sets,
    val_rollouts,
    val_max_steps,
    val_planner,
    val_replan_every,
    run_dir,
    resume,
    init_from,
    steps,
):
    """Train the run's policy (--policy: goal-diffusion, diffusion-policy, dp3, act, goal-act, ...) on episodes.

    Bad episode files are skipped and listed, as 'cogrobot data prepare' does (--strict stops instead)."""
    from cogrobot.policy.train import TASK, train_policy

    assembler, run = _prepare(config, TASK, run_dir, steps)
    rollouts = None
    if val_sim is not None:
        from cogrobot.config import apply_sets
        from cogrobot.control.validation import RolloutValidation

        rollouts = RolloutValidation(
            assembler.registry,
            val_sim,
            apply_sets({}, val_sets),
            episodes=val_rollouts,
            max_steps=val_max_steps,
            planner=val_planner,
            replan_every=val_replan_every,
        )
    result = train_policy(
        assembler, run, episodes, resume=resume, init_from=init_from, strict=strict, rollouts=rollouts, log=click.echo
    )
    _report(result)


@train.command("export")
@click.argument("source", type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(file_okay=False), help="New run folder to write.")
@click.option(
    "--weights",
    type=click.Choice(["ema", "model"]),
    default="ema",
    show_default=True,
    help="The checkpoint's EMA weights (what a training exports) or its raw model weights.",
)
def export(source, out, weights):
    """A checkpoint's weights (SOURCE: a checkpoint folder, or a training folder for its latest) as the model of
    a new run folder, e.g. a policy's last step where held-out scoring exported an earlier best:
    `cogrobot train export RUN/train/policy --out RUN-last`, then `cogrobot eval --policy RUN-last`."""
    from cogrobot.registry import get_registry
    from cogrobot.train.state import export_checkpoint

    click.echo(f"wrote {export_checkpoint(source, out, get_registry(), ema=weights == 'ema')}")


@train.command("curves")
@click.argument("paths", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print the curves as JSON instead of markdown tables.")
def curves(paths, as_json):
    """Held-out learning curves of every training under PATHS (a training folder, a run, an ablation's output,
    runs/) that scores held-out data (train.eval_every > 0): per evaluation its scores and the mean training loss
    since the one before, the best step in bold, and whether the training finished, stopped early or is still
    unfinished. Reads what trainings write, also while they run."""
    from cogrobot.train.curves import find_curves, markdown

    found = find_curves(list(paths))
    click.echo(json.dumps(found, indent=1) if as_json else "\n".join(markdown(c) for c in found))


@train.command("prune")
@click.argument("paths", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--keep", type=click.IntRange(min=1), default=1, show_default=True, help="Newest checkpoints to keep.")
@click.option("--latents", is_flag=True, help="Also delete autoencoders' cached latents (encoded again on demand).")
@click.option("--dry-run", is_flag=True, help="Say what would be deleted; delete nothing.")
def prune(paths, keep, latents, dry_run):
    """Free disk: in every finished training under PATHS (run folders, an ablation's output, runs/), delete all
    but the newest --keep checkpoints; trainings not finished (no exported weights and summary yet, or being
    extended past their summary) are left whole. Resuming still works from the newest checkpoint, and finished
    `cogrobot run` stages stay reused."""
    from cogrobot.train.state import prune_trainings

    records = prune_trainings(list(paths), keep, latents=latents, dry_run=dry_run)
    if not records:
        raise click.ClickException(
            f"no training folder (<run>/train/<task>/ with checkpoints/) under {', '.join(paths)}"
        )
    verb = "would delete" if dry_run else "deleted"
    for r in records:
        if not r["finished"]:
            click.echo(f"{r['train_dir']}: not finished, left whole")
        elif r["removed"]:
            click.echo(f"{r['train_dir']}: {verb} {len(r['removed'])} folders ({r['bytes'] / 1e6:.1f} MB)")
    total = sum(r["bytes"] for r in records)
    click.echo(f"{len(records)} trainings; {verb} {total / 1e9:.2f} GB")
