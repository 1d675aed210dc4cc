"""``cogrobot run`` and ``cogrobot config show``."""

from __future__ import annotations

from pathlib import Path

import click

from cogrobot.cli.common import config_options


@click.group()
def config():
    """Inspect run configs."""


@config.command("show")
@click.argument("file", required=False, type=click.Path(dir_okay=False))
@config_options
def show(config):
    """Print the resolved config (FILE or the embedded default, with flags applied) as YAML."""
    from cogrobot.config import resolve
    from cogrobot.registry import get_registry

    click.echo(resolve(config, get_registry()).to_yaml(), nl=False)


@click.command()
@config_options
@click.option(
    "--run-dir", type=click.Path(file_okay=False), default=None, help="Run directory (default: <output_dir>/<name>)."
)
@click.option("--force", is_flag=True, help="Redo every stage, even in a directory of another config.")
@click.option("--plan", is_flag=True, help="Only say which stages would be reused and which would run (and why).")
def run(config, run_dir, force, plan):
    """Resolve the config, build every component and run the experiment's stages."""
    from cogrobot.experiment.stages import run_experiment
    from cogrobot.registry import get_registry

    ctx = run_experiment(config, run_dir, registry=get_registry(), force=force, plan=plan, log=click.echo)
    if plan:
        would = [name for name, what in ctx.plan.items() if what == "run"]
        click.echo(
            f"{ctx.run.root}: {len(ctx.plan) - len(would)} stages reused, would run: {', '.join(would) or 'none'}"
        )
        return
    click.echo(f"run directory: {ctx.run.root}")
    if "evaluate" in ctx.results:
        click.echo(ctx.run.metrics_table.read_text(), nl=False)
    if "report" in ctx.results:
        click.echo(f"report: {ctx.run.report_file} (open it in a browser)")  # this run's, also in a copied one


@click.command()
@click.argument("configs", nargs=-1, type=click.Path(dir_okay=False))
@click.option(
    "--over",
    "over",
    multiple=True,
    metavar="KEY=V1,V2",
    help="Field to vary, e.g. --over conditioner=none,concat,cross-attention (repeatable: a grid).",
)
@click.option("--seeds", default=1, show_default=True, type=click.IntRange(1), help="Seeds per variant.")
@click.option("--set", "sets", multiple=True, metavar="KEY.PATH=VALUE", help="Override a field in every run.")
@click.option(
    "--out",
    default="runs/ablation",
    show_default=True,
    type=click.Path(file_okay=False),
    help="Folder for the runs, their shared cache and the table.",
)
@click.option("--plan", is_flag=True, help="Only say, run by run, which stages would be reused and which would run.")
@click.option(
    "--shard",
    default=None,
    metavar="I/N",
    help="Run only runs I, I+N, I+2N, ... (from 0, variant by variant, seed by seed), to share the ablation among N "
    "processes on one --out; a stage two need is made once. Writes no table: run the same command without --shard "
    "afterwards (every run reused) for it.",
)
def ablate(configs, over, seeds, sets, out, plan, shard):
    """Run CONFIGS (one per dataset; default: the embedded config) over variants and seeds; write a table."""
    from cogrobot.experiment.ablate import parse_shard, run_ablation
    from cogrobot.registry import get_registry

    part = parse_shard(shard) if shard is not None else None
    result = run_ablation(
        list(configs) or [None], list(over), seeds, out, get_registry(), list(sets), log=click.echo, plan=plan,
        shard=part,
    )  # fmt: skip
    if plan:
        for p in result["plan"]:
            would = [name for name, what in p["stages"].items() if what == "run"]
            click.echo(f"{p['run_dir']}: would run {', '.join(would) or 'nothing (all reused)'}")
        return
    if part is not None:
        click.echo(
            f"shard {shard}: {len(result['runs'])} of the runs done; when every shard has finished, the same command "
            "without --shard writes the table (reusing every run)"
        )
        return
    click.echo((Path(out) / "ablation.md").read_text(), nl=False)
    click.echo(f"{len(result['runs'])} runs; table in {Path(out) / 'ablation.md'}")
