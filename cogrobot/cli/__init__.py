"""The ``cogrobot`` command line: a thin layer of click options over the library. Subcommands load lazily
so ``--help`` stays fast.

The CLI is the edge where the plugin registry is looked up (``get_registry()``) and handed down; a
command parses its options, calls one library function and prints. Every
:class:`~cogrobot.core.errors.CogrobotError` is printed as one line and exits 2, and so is an
``OSError`` of a full disk or quota (ENOSPC, EDQUOT) with the file it names.

Global options (before the subcommand) set how the process uses the CPU, through
:mod:`cogrobot.runtime`: ``--threads N`` (or ``COGROBOT_THREADS``; default: the cores other
processes leave free, re-checked while training) and ``--compile auto|on|off`` (or
``COGROBOT_COMPILE``). OpenMP's wait policy is set here, before torch loads.
"""

from __future__ import annotations

import importlib
import os
import sys

from cogrobot import __version__, runtime

runtime.prepare_environment()  # OpenMP reads its variables once, when torch loads it

import click  # noqa: E402

from cogrobot.core.errors import CogrobotError  # noqa: E402

#: subcommand -> "module:attribute" of its click command.
COMMANDS = {
    "plugins": "cogrobot.cli.plugins:plugins",
    "registry": "cogrobot.cli.plugins:registry",
    "config": "cogrobot.cli.run:config",
    "run": "cogrobot.cli.run:run",
    "ablate": "cogrobot.cli.run:ablate",
    "eval": "cogrobot.cli.eval:eval_cmd",
    "eval-table": "cogrobot.cli.eval:eval_table",
    "eval-flow": "cogrobot.cli.eval:eval_flow",
    "eval-video": "cogrobot.cli.eval:eval_video",
    "data": "cogrobot.cli.data:data",
    "train": "cogrobot.cli.train:train",
    "predict": "cogrobot.cli.predict:predict",
    "policy": "cogrobot.cli.policy:policy",
    "teleop": "cogrobot.cli.teleop:teleop",
    "sim": "cogrobot.cli.sim:sim",
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return sorted(COMMANDS)

    def get_command(self, ctx, name):
        if name not in COMMANDS:
            return None
        module, attr = COMMANDS[name].split(":")
        return getattr(importlib.import_module(module), attr)

    def invoke(self, ctx):
        saved = runtime.snapshot()  # a command run inside another program (tests) leaves its threads as they were
        try:
            return super().invoke(ctx)
        except CogrobotError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(exc.exit_code)
        except OSError as exc:  # a full disk or quota that no writer named: still one line, with its file name
            from cogrobot.io import no_space

            err = no_space(exc)
            if err is None:
                raise
            click.echo(f"error: {err}", err=True)
            sys.exit(err.exit_code)
        finally:
            runtime.restore(saved)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cogrobot")
@click.option(
    "--threads",
    type=click.IntRange(min=1),
    default=None,
    envvar=runtime.THREADS_ENV,
    help="Torch threads for every command (default: the cores other processes leave free, re-checked while "
    "training; also COGROBOT_THREADS).",
)
@click.option(
    "--compile",
    "compile_mode",
    type=click.Choice(runtime.COMPILE_MODES),
    default=None,
    help="torch.compile the DiT: auto (a training once it has run long enough to pay for it; eval and policy goals "
    "decide once from the plans they will make, on from 300), on, off (also COGROBOT_COMPILE).",
)
def main(threads, compile_mode):
    """cogrobot: flow-guided video prediction as a bimanual robot policy."""
    if compile_mode:
        os.environ[runtime.COMPILE_ENV] = compile_mode
    runtime.configure_threads(threads)
