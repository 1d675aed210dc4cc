"""``cogrobot eval``: closed-loop success rate of a policy (with a planner) in a simulator."""

from __future__ import annotations

import json

import click


def _ensemble_choice(value: str | None) -> float | str:
    """``--temporal-ensemble``: None -> 'policy' (its own setting), 'off', or the decay m >= 0 as a float."""
    if value is None:
        return "policy"
    if value.strip().lower() == "off":
        return "off"
    try:
        m = float(value)
    except ValueError:
        m = -1.0
    if not m >= 0 or m == float("inf"):
        raise click.BadParameter(f"expected 'off' or a number m >= 0 (ACT: 0.01), got {value!r}")
    return m


@click.command("eval")
@click.option(
    "--sim", "sim_name", required=True, metavar="NAME", help="Simulator plugin, e.g. aloha, robosuite or realman."
)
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
    "--replan-every",
    default=None,
    type=click.IntRange(1),
    help="Control steps between video plans [default: the 'every' of the goal cache the policy trained on, else 8].",
)
@click.option(
    "--goal-frame",
    default=None,
    type=int,
    help="Predicted frame used as the goal [default: the policy's planner_goal_frame when it trained on one, "
    "else -1, the last].",
)
@click.option(
    "--frame-interval",
    default=2,
    show_default=True,
    type=click.IntRange(1),
    help="Control steps between predicted frames (the clips' data.interval); sets oracle goals.",
)
@click.option("--sample-steps", default=10, show_default=True, type=click.IntRange(1), help="DDIM steps per plan.")
@click.option(
    "--static-px",
    default=None,
    type=click.FloatRange(min=0),
    help="Flow-guided compositing threshold of a video planner, in px (0: none) [default: the planner run's "
    "sampling.static_px].",
)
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
@click.option(
    "--workers",
    default=1,
    show_default=True,
    type=click.IntRange(0),
    help="Processes that run episodes side by side, each with its own simulator, policy and planner "
    "(0: one per CPU core); the per-episode results are those of --workers 1.",
)
@click.option(
    "--threads",
    default=1,
    show_default=True,
    type=click.IntRange(1),
    help="Torch threads per episode (results match only between runs with the same count).",
)
@click.option(
    "--temporal-ensemble",
    "temporal_ensemble",
    default=None,
    metavar="M|off",
    callback=lambda ctx, param, value: _ensemble_choice(value),
    help="ACT's temporal ensembling: predict a chunk every step and execute the mean of every chunk's action for "
    "it, weights exp(-M i), i = 0 the oldest (ACT: 0.01); 'off' = receding horizon (n_action_steps per chunk) "
    "[default: the policy's temporal_ensemble field (act: 0.01), else off].",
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
    static_px,
    animations,
    first_env_seed,
    sets,
    out,
    workers,
    threads,
    temporal_ensemble,
):
    """Reset the simulator per seed (seeds x runs), run the policy closed loop, report success rates.

    A killed evaluation resumes: the same command goes on from OUT/episodes.jsonl (docs/policy.md)."""
    from cogrobot.config import ClosedLoopConfig, apply_sets
    from cogrobot.control.goal_cache import goal_settings
    from cogrobot.control.parallel import default_workers
    from cogrobot.control.trained import evaluate_trained
    from cogrobot.registry import get_registry

    params = apply_sets({}, sets)
    if task is not None:
        params["task"] = task
    replan_every, goal_frame = goal_settings(policy_path, replan_every, goal_frame, log=click.echo)
    cfg = ClosedLoopConfig(
        seeds=seeds,
        runs=runs,
        max_steps=max_steps,
        replan_every=replan_every,
        goal_frame=goal_frame,
        animations=animations,
        first_env_seed=first_env_seed,
    )
    summary, out = evaluate_trained(
        get_registry(),
        sim_name,
        params,
        policy_path,
        planner,
        cfg,
        out,
        sample_steps=sample_steps,
        frame_interval=frame_interval,
        workers=min(workers or default_workers(), seeds * runs),
        threads=threads,
        temporal_ensemble=temporal_ensemble,
        static_px=static_px,
    )
    click.echo(
        json.dumps(
            {
                k: summary[k]
                for k in (
                    "success_rate",
                    "mean",
                    "std",
                    "wilson_95",
                    "failures",
                    "seconds_per_step",
                    "temporal_ensemble",
                    "compile",
                    "compile_failed",
                )
            },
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
    help="Row name for each EVAL in order (default: policy type / planner); equal labels share a row, and "
    "evaluations of one row on one task (e.g. two training seeds) are pooled, paired with the baseline's in order.",
)
@click.option(
    "--baseline",
    default=None,
    metavar="LABEL",
    help="Row to compare with: adds each other row's difference to it, paired by seed (matched initial states).",
)
@click.option(
    "--runs",
    default=None,
    type=int,
    metavar="N",
    help="Only the first N runs of every seed of each EVAL (the episodes 'cogrobot eval --runs N' makes: "
    "e.g. the paper's 20 trials as runs 0-1 of a 10 x 10; the same actions where both ran the DiT under one "
    "compile mode, eval.json's compile) [default: all].",
)
@click.option("--out", default=None, type=click.Path(dir_okay=False), help="Also write the table to this file.")
def eval_table(evals, labels, baseline, runs, out):
    """Markdown table of closed-loop success from eval.json files or their folders.

    Cells: mean ± std of the per-seed rates in %, successes/episodes and the pooled rate's 95% Wilson
    interval; with --baseline, a second table of differences to that row, paired by seed.
    """
    from cogrobot.control.closed_loop import first_runs, read_eval_summary, success_table
    from cogrobot.core.errors import ConfigError
    from cogrobot.io import write_text

    if labels and len(labels) != len(evals):
        raise ConfigError(f"--label given {len(labels)} times for {len(evals)} evaluations; give one per EVAL or none")
    summaries = [read_eval_summary(e) for e in evals]
    if runs is not None:
        summaries = [first_runs(s, runs, str(e)) for s, e in zip(summaries, evals)]
        for s, e in zip(summaries, evals):
            alone = s["first_runs"]["compile_alone"]
            if s.get("compile") not in (None, alone):
                click.echo(
                    f"note: {e} ran its DiT with compile {s['compile']}; 'cogrobot eval --runs {runs}' alone would "
                    f"choose {alone} (fewer plans), so its actions could differ in the last bits: give it --compile",
                    err=True,
                )
    table = success_table(summaries, list(labels) or None, baseline)
    click.echo(table, nl=False)
    if out:
        write_text(out, table)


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
@click.option("--split", default="val", show_default=True, help="Split to score (train: clips the models trained on).")
@click.option("--clips", default=16, show_default=True, type=click.IntRange(1), help="Clips, evenly spaced.")
@click.option("--seed", default=0, show_default=True, type=int, help="Sampling noise seed (clip i uses seed + i).")
@click.option("--steps", default=10, show_default=True, type=click.IntRange(1), help="DDIM steps per generated video.")
@click.option(
    "--set",
    "sets",
    multiple=True,
    metavar="sampling.FIELD=VALUE",
    help="Sample the trained models otherwise than the run does, e.g. sampling.static_px=0 (no compositing).",
)
@click.option(
    "--out",
    "out_dir",
    default=None,
    type=click.Path(file_okay=False),
    help="Folder for metrics.json and metrics.md (default: the run's own, replacing the scores it holds).",
)
def eval_video(run_dir, data_dir, split, clips, seed, steps, sets, out_dir):
    """Video metrics of a run trained stage by stage (`cogrobot train ...`), as `cogrobot run` scores its own.

    Plans each clip from its first frame and instruction (text-to-flow then flow-to-video, or sft),
    scores PSNR/SSIM/LPIPS/FVD, flow EPE against zero flow, a still frame, the autoencoder's ceiling and,
    for flow-to-video, the clip from the ground-truth flow; writes RUN/metrics.json and metrics.md.
    LPIPS/FVD weights come from the `eval` section of the video model's run.yaml. `--out` keeps a run's
    own scores: e.g. the same models scored on more clips beside them.
    """
    from pathlib import Path

    from cogrobot.config import with_sets
    from cogrobot.core.errors import ConfigError
    from cogrobot.eval.evaluate import markdown_table, write_metrics
    from cogrobot.experiment.scoring import score_video_run
    from cogrobot.registry import get_registry
    from cogrobot.rundir import VIDEO_TASKS, RunDir

    run = RunDir(run_dir)
    task = next((t for t in VIDEO_TASKS if run.training(t).has_model()), None)
    if task is None:
        raise ConfigError(f"{run_dir}: no video model (train/flow-to-video/model or train/sft/model)")
    config = run.training(task).trained_config()
    sampling = None
    if sets:  # the run's own sampling section, then the overrides
        sampling = with_sets(config.model_copy(update={"sampling": run.sampling(config)}), list(sets), ("sampling",))
        sampling = sampling.sampling
    data_dir = data_dir or run.trained_data_dir(task)
    result, _, video_task = score_video_run(
        run, data_dir, get_registry(), clips=clips, seed=seed, steps=steps, sampling=sampling,
        eval_config=config.eval, split=split,
    )  # fmt: skip
    json_path, table_path = run.metrics_file, run.metrics_table
    if out_dir:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        json_path, table_path = Path(out_dir) / json_path.name, Path(out_dir) / table_path.name
    path = write_metrics(result, json_path, table_path)
    how = "".join(f", {item}" for item in sets)
    click.echo(
        f"{video_task}: {len(result['clips'])} clips of {data_dir} ({split}), seed {seed}, {steps} DDIM steps{how}"
    )
    click.echo(markdown_table(result), nl=False)
    click.echo(f"wrote {path} and {table_path.name}")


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
    from cogrobot.core.errors import ConfigError
    from cogrobot.experiment.scoring import score_flow_run, write_flow_preview
    from cogrobot.io import write_json
    from cogrobot.media import IMAGE_SUFFIXES, checked_path
    from cogrobot.registry import get_registry
    from cogrobot.rundir import RunDir

    if preview:
        checked_path(preview, IMAGE_SUFFIXES + (".gif",), "--preview")
    run = RunDir(run_dir)
    if not run.training("text-to-flow").has_model():
        raise ConfigError(f"{run_dir}: no text-to-flow model (train/text-to-flow/model)")
    data_dir = data_dir or run.trained_data_dir("text-to-flow")
    result, panels = score_flow_run(
        run,
        data_dir,
        get_registry(),
        split=split,
        clips=clips,
        seed=seed,
        steps=steps,
        preview_clips=preview_clips if preview else 0,
    )

    def fmt(s):
        ci = f" [{s['ci_low']:.3f}, {s['ci_high']:.3f}]" if s["ci_low"] is not None else ""
        return f"{s['mean']:.3f} ± {(s['std'] or 0):.3f}{ci}"

    click.echo(f"{result['clips']} clips of {split}, seed {seed}, {steps} DDIM steps")
    click.echo(f"flow EPE (px)            {fmt(result['epe'])}")
    click.echo(f"zero-flow EPE (px)       {fmt(result['epe_zero_flow'])}")
    click.echo(f"EPE - zero-flow (paired) {fmt(result['epe_minus_zero'])}")
    click.echo(f"autoencoder floor (px)   {fmt(result['epe_autoencoder'])}  (the GT flow through the autoencoder)")
    click.echo(f"clips where the model beats zero flow: {result['clips_beating_zero']} / {result['clips']}")
    if out:
        write_json(out, result)
    if preview:
        grid, gif = write_flow_preview(preview, panels, result["per_clip"])
        click.echo(f"preview: {grid} and {gif} (rows per clip: RGB, ground-truth flow, generated flow)")
