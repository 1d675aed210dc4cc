"""``cogrobot teleop``: replay hand-tracking recordings into episodes; write a known-answer example recording."""

from __future__ import annotations

from pathlib import Path

import click


@click.group()
def teleop():
    """Teleoperation: retarget recorded hand tracking to joint commands (see docs/teleop.md)."""


@teleop.command("replay")
@click.argument("recording", type=click.Path(dir_okay=False))
@click.option(
    "--embodiment", "embodiment_name", default=None, help="Embodiment plugin (default with --sim: the simulator's)."
)
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Folder for the episode file.")
@click.option("--sim", "sim_name", default=None, help="Drive this simulator plugin and record its frames.")
@click.option("--task", default=None, help="Simulator task (default: the simulator's default task).")
@click.option(
    "--sim-set", "sim_sets", multiple=True, metavar="KEY=VALUE", help="Simulator config field, e.g. image_size=128."
)
@click.option("--seed", default=0, show_default=True, help="Simulator reset seed.")
@click.option("--config", "config_path", default=None, type=click.Path(dir_okay=False), help="Teleop config YAML.")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE", help="Teleop config field, e.g. max_step=0.05.")
@click.option(
    "--instruction", default="", help="Task instruction (default: the recording header's, or the simulator's)."
)
@click.option("--image-size", default=128, show_default=True, help="Size of the drawn sketch camera without --sim.")
@click.option("--force", is_flag=True, help="Overwrite an existing episode file.")
def replay_cmd(
    recording,
    embodiment_name,
    out_dir,
    sim_name,
    task,
    sim_sets,
    seed,
    config_path,
    sets,
    instruction,
    image_size,
    force,
):
    """Retarget RECORDING (JSON lines) for an embodiment and write OUT/<name>.hdf5.

    Without --sim there is no video: the episode's only camera is 'kinematic_sketch', drawn from the joints.
    """
    from tqdm import tqdm

    from cogrobot.config import apply_sets
    from cogrobot.core.errors import ConfigError
    from cogrobot.data.episodes import write_episode
    from cogrobot.registry import get_registry
    from cogrobot.teleop import load_teleop_config, read_recording
    from cogrobot.teleop import replay as run_replay
    from cogrobot.teleop.replay import select_samples

    rec = read_recording(recording)
    cfg = load_teleop_config(config_path, apply_sets({}, sets, "--set"))
    target = Path(out_dir) / (Path(recording).name.split(".")[0] + ".hdf5")
    if target.exists() and not force:
        raise ConfigError(f"{target} exists; pass --force to overwrite it")
    reg = get_registry()
    sim = None
    if sim_name:
        params = apply_sets({}, sim_sets, "--sim-set")
        if task:
            params["task"] = task
        sim = reg.build("simulator", sim_name, params)
        if embodiment_name and embodiment_name != sim.embodiment:
            sim.close()
            raise ConfigError(
                f"simulator '{sim_name}' drives embodiment '{sim.embodiment}', not '{embodiment_name}'; "
                f"drop --embodiment or pass --embodiment {sim.embodiment}"
            )
        embodiment_name = sim.embodiment
    elif task or sim_sets:
        raise ConfigError("--task and --sim-set need --sim")
    if not embodiment_name:
        raise ConfigError(f"give --embodiment (valid embodiments: {', '.join(reg.names('embodiment'))}) or --sim")
    emb = reg.build("embodiment", embodiment_name, {})
    n = len(select_samples(rec, cfg, sim)[0])
    try:
        with tqdm(total=n, desc="retarget", unit="sample") as bar:
            episode, stats = run_replay(
                rec,
                emb,
                cfg,
                instruction=instruction,
                sim=sim,
                sim_seed=seed,
                image_size=image_size,
                progress=bar.update,
            )
    finally:
        if sim is not None:
            sim.close()
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    write_episode(target, episode)
    click.echo(f"wrote {target}: {len(episode)} steps at {episode.fps:g} Hz, cameras {', '.join(episode.cameras)}")
    click.echo(stats.summary())
    for arm, done in stats.executed.items():
        if stats.samples and done < 0.5 * stats.samples:
            click.echo(
                f"warning: the {arm} arm executed only {done} of {stats.samples} samples; check T1/T2 and max_step "
                "in the teleop config (docs/teleop.md)",
                err=True,
            )
    if "failure" in episode.attrs:
        click.echo(f"simulator failed: {episode.attrs['failure']}")
    elif sim is not None:
        click.echo(f"task success: {episode.attrs['success']}")


@teleop.command("example")
@click.option("--embodiment", "embodiment_name", required=True, help="Embodiment plugin whose FK makes the poses.")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False), help="Recording to write (.jsonl).")
@click.option("--steps", default=120, show_default=True, help="Samples (at 60 Hz).")
@click.option("--seed", default=0, show_default=True, help="Seed of the joint trajectory.")
@click.option("--config", "config_path", default=None, type=click.Path(dir_okay=False), help="Teleop config YAML.")
@click.option("--instruction", default="wave both arms", show_default=True, help="Instruction in the header.")
def example_cmd(embodiment_name, out_path, steps, seed, config_path, instruction):
    """Write a recording whose answer is known: wrist poses by FK of a smooth joint trajectory."""
    import numpy as np

    from cogrobot.registry import get_registry
    from cogrobot.teleop import load_teleop_config, write_recording
    from cogrobot.teleop.synthetic import recording_from_joints, wave_trajectory

    emb = get_registry().build("embodiment", embodiment_name, {})
    cfg = load_teleop_config(config_path)
    q = wave_trajectory(emb, steps, seed=seed)
    write_recording(out_path, recording_from_joints(emb, q, cfg, instruction=instruction))
    np.save(Path(out_path).with_suffix(".joints.npy"), q)
    click.echo(
        f"wrote {out_path} ({steps} samples) and the joint trajectory {Path(out_path).with_suffix('.joints.npy')}"
    )
