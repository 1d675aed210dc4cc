"""``cogrobot eval``: closed-loop success rate of a policy (with a planner) in a simulator."""

from __future__ import annotations

import json
from pathlib import Path

import click


@click.command("eval")
@click.option("--sim", "sim_name", required=True, metavar="NAME", help="Simulator plugin, e.g. aloha or robosuite.")
@click.option("--task", default=None, help="Task of the simulator (default: the simulator's default task).")
@click.option(
    "--policy",
    "policy_path",
    required=True,
    type=click.Path(exists=True),
    help="Trained policy: a run directory (train/policy/model) or a model folder.",
)
@click.option(
    "--planner",
    default=None,
    metavar="RUN|oracle",
    help="Video run directory whose generators predict goals, or 'oracle' (expert goals). "
    "Required for goal-conditioned policies, ignored by diffusion-policy.",
)
@click.option("--seeds", default=10, show_default=True, type=click.IntRange(1), help="Seeds (groups of runs).")
@click.option("--runs", default=10, show_default=True, type=click.IntRange(1), help="Runs per seed.")
@click.option("--max-steps", default=200, show_default=True, type=click.IntRange(1), help="Steps per episode.")
@click.option(
    "--replan-every", default=8, show_default=True, type=click.IntRange(1), help="Control steps between video plans."
)
@click.option("--goal-frame", default=-1, show_default=True, type=int, help="Predicted frame used as the goal.")
@click.option(
    "--frame-interval",
    default=2,
    show_default=True,
    type=click.IntRange(1),
    help="Control steps between predicted frames (the clips' data.interval); sets oracle goals.",
)
@click.option("--sample-steps", default=10, show_default=True, type=click.IntRange(1), help="DDIM steps per plan.")
@click.option("--animations", default=2, show_default=True, type=click.IntRange(0), help="Rollouts to animate.")
@click.option(
    "--first-env-seed",
    default=100_000,
    show_default=True,
    type=click.IntRange(0),
    help="Simulator seed of seed 0 run 0 (seed s, run r: +1000 s + r); kept apart from demonstration seeds.",
)
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE", help="Simulator config field, e.g. image_size=64.")
@click.option(
    "--out",
    default=None,
    type=click.Path(file_okay=False),
    help="Output folder (default: <policy run>/eval/<sim>-<task>-<planner>).",
)
def eval_cmd(
    sim_name,
    task,
    policy_path,
    planner,
    seeds,
    runs,
    max_steps,
    replan_every,
    goal_frame,
    frame_interval,
    sample_steps,
    animations,
    first_env_seed,
    sets,
    out,
):
    """Reset the simulator per seed (seeds x runs), run the policy closed loop, report success rates."""
    import yaml

    from cogrobot.control.closed_loop import EvalConfig, evaluate
    from cogrobot.control.loading import load_planner, load_policy
    from cogrobot.core.errors import ConfigError
    from cogrobot.policy.control import RecedingHorizon
    from cogrobot.registry import get_registry

    params = {}
    for item in sets:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set '{item}': expected KEY=VALUE")
        params[key.strip()] = yaml.safe_load(value)
    if task is not None:
        params["task"] = task
    policy = load_policy(policy_path)
    plan = load_planner(planner, steps=sample_steps, frame_interval=frame_interval)
    if policy.uses_goal and plan is None:
        raise ConfigError(f"policy '{policy.name}' is goal-conditioned: give --planner RUN or --planner oracle")
    if not policy.uses_goal:
        plan = None
    sim = get_registry().build("simulator", sim_name, params)
    cfg = EvalConfig(
        seeds=seeds,
        runs=runs,
        max_steps=max_steps,
        replan_every=replan_every,
        goal_frame=goal_frame,
        animations=animations,
        first_env_seed=first_env_seed,
    )
    label = "none" if plan is None else ("oracle" if planner == "oracle" else Path(planner).name)
    out = Path(out) if out else Path(policy_path) / "eval" / f"{sim_name}-{sim.config.task}-{label}"
    try:
        summary = evaluate(sim, lambda: RecedingHorizon(policy), plan, cfg, out)
    finally:
        sim.close()
    summary["policy"], summary["planner"] = str(policy_path), label
    summary["policy_type"] = policy.name
    summary["simulator"], summary["task"] = sim_name, sim.config.task
    from cogrobot.io import write_json

    write_json(out / "eval.json", summary)
    click.echo(
        json.dumps(
            {k: summary[k] for k in ("success_rate", "mean", "std", "wilson_95", "failures", "seconds_per_step")},
            indent=1,
        )
    )
    click.echo(
        f"success {summary['mean']:.2f} ± {summary['std']:.2f} over {seeds} seeds x {runs} runs; "
        f"details in {out / 'eval.json'}"
    )


@click.command("eval-table")
@click.argument("evals", nargs=-1, required=True, type=click.Path(exists=True))
@click.option(
    "--label",
    "labels",
    multiple=True,
    help="Row name for each EVAL in order (default: policy type / planner); equal labels share a row.",
)
@click.option("--out", default=None, type=click.Path(dir_okay=False), help="Also write the table to this file.")
def eval_table(evals, labels, out):
    """Markdown table of closed-loop success (mean ± std over seeds) from eval.json files or their folders."""
    from cogrobot.control.closed_loop import success_table
    from cogrobot.core.errors import ConfigError
    from cogrobot.io import read_json, write_text

    if labels and len(labels) != len(evals):
        raise ConfigError(f"--label given {len(labels)} times for {len(evals)} evaluations; give one per EVAL or none")
    summaries = []
    for e in evals:
        path = Path(e) / "eval.json" if Path(e).is_dir() else Path(e)
        if not path.is_file():
            raise ConfigError(f"{path}: no eval.json (run 'cogrobot eval' first)")
        data = read_json(path)
        if "mean" not in data or "task" not in data:
            raise ConfigError(f"{path}: not an eval.json written by 'cogrobot eval' (no 'mean' or 'task')")
        summaries.append(data)
    table = success_table(summaries, list(labels) or None)
    click.echo(table, nl=False)
    if out:
        write_text(out, table)
