"""``cogrobot predict --run DIR --frame IMG --text "..." --out DIR``: one plan from a trained run."""

from __future__ import annotations

import json

import click


@click.command()
@click.option(
    "--run",
    "run_dir",
    required=True,
    type=click.Path(file_okay=False, exists=True),
    help="Run directory whose train/ folder holds the trained generators.",
)
@click.option(
    "--frame",
    required=True,
    type=click.Path(dir_okay=False, exists=True),
    help="Image file of the current observation (resized to the generator's size).",
)
@click.option("--text", required=True, help="The instruction.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Folder for the outputs.")
@click.option(
    "--video-model",
    type=click.Choice(["auto", "flow-to-video", "sft"]),
    default="auto",
    show_default=True,
    help="Which video generator predicts the RGB clip (auto: flow-to-video when trained, else sft).",
)
@click.option("--steps", type=int, default=None, help="DDIM steps per generator (default: the generator's own).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the sampling noise.")
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["gif", "mp4"]),
    default="gif",
    show_default=True,
    help="Animation format of the flow video and the clip.",
)
@click.option("--device", default="cpu", show_default=True, help="Torch device, e.g. cuda.")
def predict(run_dir, frame, text, out_dir, video_model, steps, seed, fmt, device):
    """Write the generated flow video, the decoded flow (pixels) and the predicted clip for FRAME + TEXT."""
    from cogrobot.control.predict import predict as run_predict
    from cogrobot.control.predict import read_frame
    from cogrobot.registry import get_registry

    record = run_predict(
        run_dir,
        get_registry(),
        read_frame(frame),
        text,
        out_dir,
        steps=steps,
        seed=seed,
        video_model=video_model,
        fmt=fmt,
        device=device,
    )
    click.echo(json.dumps(record, indent=1))
