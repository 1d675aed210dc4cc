"""``cogrobot train autoencoder | text-to-flow | flow-to-video | sft``.

Every subcommand takes the run config options (``--config``, ``--generator``, ``--set train.lr=...``),
the prepared dataset (``--data``) and the run directory; it trains into ``<run_dir>/train/<task>/``.
The same command under ``torchrun --nproc_per_node N`` trains with DDP.
"""

from __future__ import annotations

import json

import click

from cogrobot.cli.common import config_options
from cogrobot.config.train import TASKS


@click.group()
def train():
    """Train the run's autoencoder and generators on a prepared dataset."""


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
    @click.option(
        "--run-dir",
        type=click.Path(file_okay=False),
        default=None,
        help="Run directory (default: <output_dir>/<name>).",
    )
    @click.option("--resume", is_flag=True, help="Continue from the newest checkpoint of this task (same loss curve).")
    @click.option(
        "--init-from",
        type=click.Path(exists=True),
        default=None,
        help="Start from this checkpoint / training folder / model folder's weights (two-stage fine-tuning).",
    )
    @click.option("--steps", type=int, default=None, help="Shortcut for --set train.steps=N.")
    def command(config, data_dir, run_dir, resume, init_from, steps):
        from pathlib import Path

        from cogrobot.train.loop import dist_info
        from cogrobot.train.tasks import train as run_training

        if steps is not None:
            per_task = {**config.train.per_task, task: {**config.train.per_task.get(task, {}), "steps": steps}}
            config = config.model_copy(update={"train": config.train.model_copy(update={"per_task": per_task})})
        run_dir = Path(run_dir) if run_dir else Path(config.output_dir) / config.name
        result = run_training(task, config, run_dir, data_dir, resume=resume, init_from=init_from, log=click.echo)
        if dist_info()[0] == 0:
            click.echo(json.dumps({k: v for k, v in result.items()}, indent=1, default=str))

    return command


_SUMMARIES = {
    "autoencoder": "Train the video autoencoder on RGB clips and flow videos (once per dataset; frozen afterwards).",
    "text-to-flow": "Train the text-to-flow generator: flow video from (first frame, text).",
    "flow-to-video": "Train the flow-to-video generator: RGB clip from (first frame, text, flow video).",
    "sft": "Train the SFT baseline: RGB clip from (first frame, text), no flow.",
}
for _task in TASKS:
    _task_command(_task, _SUMMARIES[_task])

from cogrobot.policy.cli import policy as _policy_command  # noqa: E402  (click only; torch loads when it runs)

train.add_command(_policy_command)
