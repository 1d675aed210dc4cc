"""``cogrobot policy goals``: cache a video run's predicted goals on the training episodes, for policy training."""

from __future__ import annotations

import json

import click


@click.group()
def policy():
    """Goals for training goal policies: the planner's predictions on the training episodes."""


@policy.command("goals")
@click.option(
    "--planner",
    "planner_run",
    required=True,
    type=click.Path(exists=True, file_okay=False),
    help="Video run directory whose models plan (text-to-flow then flow-to-video, or sft).",
)
@click.option(
    "--episodes",
    required=True,
    type=click.Path(exists=True),
    help="Episode file or folder: the episodes the policy trains on (held-out ones included).",
)
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Goal cache folder (made or continued).")
@click.option(
    "--every",
    default=8,
    show_default=True,
    type=click.IntRange(1),
    help="Control steps between plans: the --replan-every 'cogrobot eval' will use.",
)
@click.option("--camera", default=None, help="Camera of the episodes (default: each file's first; as data.camera).")
@click.option("--sample-steps", default=10, show_default=True, type=click.IntRange(1), help="DDIM steps per plan.")
@click.option("--seed", default=0, show_default=True, type=int, help="Noise seed of the plans.")
@click.option("--device", default="cpu", show_default=True, help="Torch device of the generators.")
@click.option("--force", is_flag=True, help="Start over when --out holds goals of another planner or settings.")
@click.option("--strict", is_flag=True, help="Stop at the first bad episode file instead of skipping it.")
def goals(planner_run, episodes, out, every, camera, sample_steps, seed, device, force, strict):
    """Cache a video run's predicted goals on the training episodes (for planner goals and goal_flow).

    From each episode's own frame at steps 0, EVERY, 2 EVERY, ... the run's planner predicts a clip (and
    its flow video), as 'cogrobot eval --planner RUN --replan-every EVERY' will. A rerun with the same
    arguments reuses what is done, so a killed run continues; other models, episodes or settings in OUT
    are refused (--force starts over). Bad episode files are skipped and listed (--strict stops). Train on it with

    \b
    cogrobot train policy --episodes EPISODES --set policy.goal_source=planner --set policy.goal_cache=OUT
    """
    from cogrobot.control.goal_cache import build_goal_cache
    from cogrobot.registry import get_registry

    summary = build_goal_cache(
        get_registry(),
        planner_run,
        episodes,
        out,
        every=every,
        camera=camera,
        sample_steps=sample_steps,
        seed=seed,
        device=device,
        force=force,
        strict=strict,
        log=click.echo,
    )
    click.echo(json.dumps(summary, indent=1))
