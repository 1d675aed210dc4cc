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
    from cogrobot.config import ClosedLoopConfig, apply_sets
    from cogrobot.control.closed_loop import evaluate
    from cogrobot.control.loading import load_planner, load_policy
    from cogrobot.core.errors import ConfigError
    from cogrobot.policy.control import RecedingHorizon
    from cogrobot.registry import get_registry

    params = apply_sets({}, sets)
    if task is not None:
        params["task"] = task
    policy = load_policy(policy_path)
    plan = load_planner(planner, steps=sample_steps, frame_interval=frame_interval)
    if policy.uses_goal and plan is None:
        raise ConfigError(f"policy '{policy.name}' is goal-conditioned: give --planner RUN or --planner oracle")
    if not policy.uses_goal:
        plan = None
    sim = get_registry().build("simulator", sim_name, params)
    cfg = ClosedLoopConfig(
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


def _trained_on(run_dir, task: str) -> str:
    """The prepared dataset ``task`` of ``run_dir`` trained on (its data.json), which must still exist."""
    from cogrobot.core.errors import ConfigError
    from cogrobot.io import read_json

    data_dir = read_json(Path(run_dir) / "train" / task / "data.json")["data_dir"]
    if not Path(data_dir).is_dir():
        raise ConfigError(f"{run_dir}: its training data {data_dir} is gone; give --data")
    return data_dir


@click.command("eval-video")
@click.option(
    "--run",
    "run_dir",
    required=True,
    type=click.Path(exists=True, file_okay=False),
    help="Run with a video model (train/flow-to-video, with train/text-to-flow, or train/sft).",
)
@click.option(
    "--data",
    "data_dir",
    default=None,
    type=click.Path(exists=True, file_okay=False),
    help="Prepared dataset (default: the one the run's video model trained on).",
)
@click.option("--clips", default=16, show_default=True, type=click.IntRange(1), help="Validation clips, evenly spaced.")
@click.option("--seed", default=0, show_default=True, type=int, help="Sampling noise seed (clip i uses seed + i).")
@click.option("--steps", default=10, show_default=True, type=click.IntRange(1), help="DDIM steps per generated video.")
def eval_video(run_dir, data_dir, clips, seed, steps):
    """Video metrics of a run trained stage by stage (`cogrobot train ...`), as `cogrobot run` scores its own.

    Plans each clip from its first frame and instruction (text-to-flow then flow-to-video, or sft),
    scores PSNR/SSIM/LPIPS/FVD, flow EPE against zero flow, a still frame, the autoencoder's ceiling and,
    for flow-to-video, the clip from the ground-truth flow; writes RUN/metrics.json and metrics.md.
    LPIPS/FVD weights come from the `eval` section of the video model's run.yaml.
    """
    from cogrobot.config import RunConfig, read_yaml
    from cogrobot.core.errors import ConfigError
    from cogrobot.eval.evaluate import markdown_table, write_metrics
    from cogrobot.experiment import score_video_run

    task = next((t for t in ("flow-to-video", "sft") if (Path(run_dir) / "train" / t / "model").is_dir()), None)
    if task is None:
        raise ConfigError(f"{run_dir}: no video model (train/flow-to-video/model or train/sft/model)")
    config = RunConfig.model_validate(read_yaml(Path(run_dir) / "train" / task / "run.yaml"))
    data_dir = data_dir or _trained_on(run_dir, task)
    result, _, video_task = score_video_run(
        run_dir, data_dir, clips=clips, seed=seed, steps=steps, eval_config=config.eval
    )
    path = write_metrics(run_dir, result)
    click.echo(f"{video_task}: {len(result['clips'])} clips of {data_dir} (val), seed {seed}, {steps} DDIM steps")
    click.echo(markdown_table(result), nl=False)
    click.echo(f"wrote {path} and metrics.md")


@click.command("eval-flow")
@click.option(
    "--run",
    "run_dir",
    required=True,
    type=click.Path(exists=True, file_okay=False),
    help="Run with a text-to-flow model.",
)
@click.option(
    "--data",
    "data_dir",
    default=None,
    type=click.Path(exists=True, file_okay=False),
    help="Prepared dataset (default: the one the run's text-to-flow model trained on).",
)
@click.option("--split", default="val", show_default=True, help="Split to score.")
@click.option("--clips", default=0, show_default=True, type=click.IntRange(0), help="Clips, evenly spaced; 0 = all.")
@click.option("--seed", default=0, show_default=True, type=int, help="Sampling noise seed (clip i uses seed + i).")
@click.option("--steps", default=10, show_default=True, type=click.IntRange(1), help="DDIM steps per flow video.")
@click.option("--out", default=None, type=click.Path(dir_okay=False), help="Write the result as JSON here too.")
@click.option(
    "--preview",
    default=None,
    type=click.Path(dir_okay=False),
    help="Also write a .png grid and a .gif beside it: per clip, its RGB frames, ground-truth and generated flow.",
)
@click.option(
    "--preview-clips", default=4, show_default=True, type=click.IntRange(1), help="Clips in the preview, evenly spaced."
)
def eval_flow(run_dir, data_dir, split, clips, seed, steps, out, preview, preview_clips):
    """End-point error of a run's generated flow against the ground truth, and against predicting zero flow.

    Prints per-metric mean ± std with a 95% t-interval, the paired difference EPE - zero-flow EPE
    (negative: the model beats predicting no motion) and the autoencoder's own EPE on the ground-truth
    flow video (the floor for any generator decoding with it).
    """
    import torch

    from cogrobot.control.planner import to_uint8
    from cogrobot.core.errors import ConfigError, DataError
    from cogrobot.data.dataset import PreparedDataset
    from cogrobot.data.store import load_normalizer
    from cogrobot.eval import metrics as M
    from cogrobot.eval.stats import summarize
    from cogrobot.experiment import evenly_spaced
    from cogrobot.io import write_json
    from cogrobot.train.predict import load_run

    if preview and Path(preview).suffix.lower() not in (".png", ".gif"):
        raise ConfigError(f"--preview {preview}: give a .png or .gif file")
    models = load_run(run_dir)
    gen, encoder = models["flow"], models["text_encoder"]
    if gen is None:
        raise ConfigError(f"{run_dir}: no text-to-flow model (train/text-to-flow/model)")
    data_dir = data_dir or _trained_on(run_dir, "text-to-flow")
    ds = PreparedDataset(data_dir, split)
    if len(ds) == 0:
        raise DataError(f"{data_dir}: split '{split}' has no clips")
    norm = load_normalizer(data_dir)
    picked = evenly_spaced(len(ds), clips) if clips else list(range(len(ds)))
    shown = {picked[j] for j in evenly_spaced(len(picked), preview_clips)}
    panels = []  # (index, RGB clip, ground-truth flow video, generated flow video), uint8 (F, H, W, 3)
    epe, zero, floor, where = [], [], [], []
    for i in picked:
        it = ds[i]
        tokens, mask = encoder.encode([it["instruction"]])
        g = torch.Generator().manual_seed(seed + i)  # one noise seed per clip
        video = gen.sample(it["first_frame"][None], tokens, mask, steps=steps, generator=g)
        mag = float(it["flow_max_mag"])
        gt = torch.as_tensor(norm.decode(to_uint8(it["flow_video"][None]), mag))[None]
        pred = torch.as_tensor(norm.decode(to_uint8(video), mag))[None]
        epe.append(float(M.epe_per_clip(pred, gt)[0]))
        zero.append(float(M.zero_flow_epe_per_clip(gt)[0]))
        with torch.no_grad():  # the autoencoder's own error on this flow video: no generator gets below it
            rec = gen.decode(gen.encode(it["flow_video"][None])).clamp(-1, 1)
        floor.append(float(M.epe_per_clip(torch.as_tensor(norm.decode(to_uint8(rec), mag))[None], gt)[0]))
        where.append((str(it["episode"]), int(it["start"])))
        if preview and i in shown:
            panels.append((i, to_uint8(it["video"][None]), to_uint8(it["flow_video"][None]), to_uint8(video)))
    diff = [a - b for a, b in zip(epe, zero)]
    result = {
        "run": str(run_dir),
        "data": str(data_dir),
        "split": split,
        "clips": len(picked),
        "seed": seed,
        "steps": steps,
        "epe": summarize(epe),
        "epe_zero_flow": summarize(zero),
        "epe_minus_zero": summarize(diff),
        "epe_autoencoder": summarize(floor),
        "clips_beating_zero": int(sum(d < 0 for d in diff)),
        "per_clip": [
            {"index": i, "episode": e, "start": t, "epe": a, "epe_zero_flow": z, "epe_autoencoder": f}
            for i, (e, t), a, z, f in zip(picked, where, epe, zero, floor)
        ],
    }

    def fmt(s):
        ci = f" [{s['ci_low']:.3f}, {s['ci_high']:.3f}]" if s["ci_low"] is not None else ""
        return f"{s['mean']:.3f} ± {(s['std'] or 0):.3f}{ci}"

    click.echo(f"{len(picked)} clips of {split}, seed {seed}, {steps} DDIM steps")
    click.echo(f"flow EPE (px)            {fmt(result['epe'])}")
    click.echo(f"zero-flow EPE (px)       {fmt(result['epe_zero_flow'])}")
    click.echo(f"EPE - zero-flow (paired) {fmt(result['epe_minus_zero'])}")
    click.echo(f"autoencoder floor (px)   {fmt(result['epe_autoencoder'])}  (the GT flow through the autoencoder)")
    click.echo(f"clips where the model beats zero flow: {result['clips_beating_zero']} / {len(picked)}")
    if out:
        write_json(out, result)
    if preview:
        grid, gif = _write_flow_preview(Path(preview), panels, result["per_clip"])
        click.echo(f"preview: {grid} and {gif} (rows per clip: RGB, ground-truth flow, generated flow)")


def _write_flow_preview(path: Path, panels, per_clip, columns: int = 5, scale: int = 2) -> tuple[Path, Path]:
    """A .png grid (``columns`` evenly spaced frames) and a .gif of every frame, three rows per clip."""
    import numpy as np

    from cogrobot.eval.animate import gif_bytes, tile_images
    from cogrobot.io import write_bytes

    scores = {r["index"]: r for r in per_clip}
    frames = panels[0][1].shape[0]
    cols = np.linspace(0, frames - 1, min(columns, frames)).round().astype(int)
    rows = [[v[c] for c in cols] for _, *videos in panels for v in videos]
    grid_path, gif_path = path.with_suffix(".png"), path.with_suffix(".gif")
    labels = [
        f"clip {i} ({scores[i]['episode']} from frame {scores[i]['start']}): EPE {scores[i]['epe']:.2f} px, "
        f"zero flow {scores[i]['epe_zero_flow']:.2f} px"
        for i, *_ in panels
    ]
    write_bytes(grid_path, _png(tile_images(rows, scale=scale), labels))
    # one GIF frame: clips side by side, rows RGB / ground-truth flow / generated flow, all at frame t
    anim = [tile_images([[p[1 + k][t] for p in panels] for k in range(3)], scale=scale) for t in range(frames)]
    anim = np.stack(anim)
    write_bytes(gif_path, gif_bytes(anim))
    return grid_path, gif_path


def _png(image, captions: list[str]) -> bytes:
    """The grid with one caption line per clip under it, as PNG bytes."""
    import io

    from PIL import Image, ImageDraw

    line = 12
    img = Image.new("RGB", (image.shape[1], image.shape[0] + line * len(captions) + 4), (255, 255, 255))
    img.paste(Image.fromarray(image), (0, 0))
    draw = ImageDraw.Draw(img)
    for k, text in enumerate(captions):
        draw.text((4, image.shape[0] + 2 + k * line), text, fill=(0, 0, 0))
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()
