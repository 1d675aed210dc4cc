"""The ``cogrobot`` command line: a thin layer of click options over the library. Subcommands load lazily
so ``--help`` stays fast.

The CLI is the edge where the plugin registry is looked up (``get_registry()``) and handed down; a
command parses its options, calls one library function and prints. Every
:class:`~cogrobot.core.errors.CogrobotError` is printed as one line and exits 2.
"""

from __future__ import annotations

import importlib
import sys

import click

from cogrobot import __version__
from cogrobot.core.errors import CogrobotError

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
        try:
            return super().invoke(ctx)
        except CogrobotError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(exc.exit_code)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cogrobot")
def main():
    """cogrobot: flow-guided video prediction as a bimanual robot policy."""
