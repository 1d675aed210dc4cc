"""``cogrobot sim``: scripted demonstrations, expert success rates, and pictures of the scenes.

cogrobot sim demos   --sim robosuite --task two-arm-lift --episodes 100 --out data/demos/two-arm-lift
cogrobot sim demos   --sim aloha --task transfer-cube --episodes 10 --geometry --out data/demos/cube
cogrobot sim demos   --sim aloha --task transfer-cube --episodes 10 --extra-cameras top,left_wrist --out data/demos/mv
cogrobot sim success --sim aloha --task transfer-cube --seeds 50
cogrobot sim render  --sim aloha --task insertion --out scene.png
cogrobot sim animate --sim robosuite --task two-arm-lift --out lift.gif
"""

from __future__ import annotations

import json

import click


def _build(sim_name: str, task: str | None, image_size: int | None, sets: tuple[str, ...], **extra):
    """Build a simulator plugin with ``task``/``image_size`` and ``--set KEY=VALUE`` fields."""
    from cogrobot.config import apply_sets
    from cogrobot.core.errors import ConfigError
    from cogrobot.registry import get_registry

    params = apply_sets(dict(extra), sets)
    reg = get_registry()
    cls = reg.get("simulator", sim_name)
    if task is not None:
        if task not in cls.tasks:
            from cogrobot.core.errors import choices

            raise ConfigError(f"simulator '{sim_name}' has no task '{task}'; valid tasks: {choices(cls.tasks)}")
        params["task"] = task
    if image_size is not None:
        params["image_size"] = image_size
    return reg.build("simulator", sim_name, params)


def sim_options(fn):
    fn = click.option(
        "--set",
        "sets",
        multiple=True,
        metavar="KEY=VALUE",
        help="Simulator config field, e.g. --set robots=[Baxter] or --set camera=top.",
    )(fn)
    fn = click.option("--task", default=None, help="Task of the simulator (default: its default task).")(fn)
    fn = click.option(
        "--sim",
        "sim_name",
        required=True,
        metavar="NAME",
        help="Simulator plugin: robosuite, aloha, realman, or another registered one (cogrobot plugins list).",
    )(fn)
    return fn


@click.group()
def sim():
    """Simulators: scripted demonstrations and pictures of the scenes (see docs/simulation.md)."""


@sim.command("demos")
@sim_options
@click.option("--episodes", default=100, show_default=True, help="Successful demonstrations to write.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Folder for episode_XXXX.hdf5.")
@click.option("--image-size", default=None, type=int, help="Camera image size (default: the simulator's, 64).")
@click.option("--first-seed", default=0, show_default=True, help="Seed of the first attempt; then +1 per attempt.")
@click.option("--max-attempts", default=None, type=int, help="Give up after this many attempts (default 2N+10).")
@click.option(
    "--geometry/--no-geometry",
    default=False,
    show_default=True,
    help="Also store each step's depth, per-pixel body ids, body poses and camera (for exact flow; "
    "one extra render per step, about 1.4-2.3x the file size; see docs/data.md).",
)
@click.option(
    "--extra-cameras",
    default=None,
    metavar="CAM,CAM",
    help="Also record these cameras of the scene every step, after the observation camera (the simulator's "
    "extra_cameras field; one more render a step each; see docs/data.md). Unknown names list the valid ones.",
)
def demos_cmd(sim_name, task, sets, episodes, out_dir, image_size, first_seed, max_attempts, geometry, extra_cameras):
    """Run the scripted expert and write only the successful episodes, with a summary."""
    from cogrobot.sim.demos import generate_demos

    extra = {"extra_cameras": [c.strip() for c in extra_cameras.split(",") if c.strip()]} if extra_cameras else {}
    s = _build(sim_name, task, image_size, sets, **extra)
    try:
        summary = generate_demos(
            s, episodes, out_dir, first_seed=first_seed, max_attempts=max_attempts, geometry=geometry
        )
    finally:
        s.close()
    click.echo(
        f"{summary['simulator']}/{summary['task']}: {summary['successes']} successes in {summary['attempts']} attempts "
        f"({summary['success_rate']:.0%}), {summary['seconds_per_episode']:.2f} s/episode, "
        f"{summary['seconds_per_success']:.2f} s per written demo -> {out_dir}"
    )
    if summary["failures"]:
        click.echo("failures: " + ", ".join(f"{k} x{v}" for k, v in summary["failures"].items()))
    if summary["successes"] < episodes:
        raise SystemExit(1)


@sim.command("success")
@sim_options
@click.option("--seeds", default=50, show_default=True, help="Number of consecutive seeds to try.")
@click.option("--first-seed", default=0, show_default=True, help="First seed.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
def success_cmd(sim_name, task, sets, seeds, first_seed, as_json):
    """Measure the scripted expert's success rate (no rendering)."""
    from cogrobot.sim.demos import success_rate

    s = _build(sim_name, task, None, sets, render=False)
    try:
        res = success_rate(s, seeds, first_seed)
    finally:
        s.close()
    if as_json:
        click.echo(json.dumps(res, indent=2))
    else:
        click.echo(
            f"{res['simulator']}/{res['task']}: {res['successes']}/{res['seeds']} "
            f"({res['success_rate']:.0%}), {res['seconds_per_episode']:.2f} s/episode"
            + (f"; failures: {res['failures']}" if res["failures"] else "")
        )


@sim.command("render")
@sim_options
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="PNG file to write.")
@click.option("--seed", default=0, show_default=True, help="Reset seed.")
@click.option("--image-size", default=256, show_default=True, help="Rendered size in pixels.")
def render_cmd(sim_name, task, sets, out, seed, image_size):
    """Render the initial scene of a task to a PNG."""
    from cogrobot import media

    media.checked_path(out, media.IMAGE_SUFFIXES)
    s = _build(sim_name, task, image_size, sets)
    try:
        obs = s.reset(seed)
    finally:
        s.close()
    media.write_image(out, obs.image)
    click.echo(f"{s.name}/{s.config.task} seed {seed}: '{s.instruction}' -> {out}")


@sim.command("animate")
@sim_options
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="GIF or MP4 file to write.")
@click.option("--seed", default=0, show_default=True, help="Reset seed.")
@click.option("--image-size", default=128, show_default=True, help="Rendered size in pixels.")
@click.option("--every", default=2, show_default=True, help="Keep every k-th frame.")
def animate_cmd(sim_name, task, sets, out, seed, image_size, every):
    """Run the scripted expert once and write an animation of the demonstration."""
    from cogrobot import media
    from cogrobot.sim.demos import run_expert

    media.checked_path(out, media.ANIMATION_SUFFIXES)
    s = _build(sim_name, task, image_size, sets)
    try:
        roll = run_expert(s, seed, record=True)
    finally:
        s.close()
    media.write_animation(out, roll.frames[::every], fps=s.control_hz / every)
    state = "success" if roll.success else f"failed ({roll.reason})"
    click.echo(f"{s.name}/{s.config.task} seed {seed}: {roll.steps} steps, {state} -> {out}")
