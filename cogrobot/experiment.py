"""The video experiment that ``cogrobot run`` performs, as pipeline stages.

episodes -> prepare -> autoencoder -> text-to-flow -> video (flow-to-video, or sft when the
conditioner is ``none``) -> evaluate -> report. The first four are *shared*: their outputs live in
``<output_dir>/cache`` keyed by what they read, so the variants of an ablation (which differ in the
conditioner only) make the data, the autoencoder and the text-to-flow model once.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cogrobot.core.errors import ConfigError, DataError


def conditioner_uses_flow(config, registry) -> bool:
    """Whether the run's conditioner takes a flow latent (False for ``none``: the SFT baseline)."""
    if config.conditioner is None:
        return False
    return registry.build("conditioner", config.conditioner.type, config.conditioner.params).uses_flow


def _folder_fingerprint(config) -> str:
    """Names, sizes and modification times of a folder source, so edited files redo the stages."""
    ep = config.episodes
    if ep.source == "simulate" or not ep.path or not Path(ep.path).exists():
        return ""
    root = Path(ep.path)
    files = sorted(p for p in ([root] if root.is_file() else root.rglob("*")) if p.is_file())
    return "|".join(f"{p.relative_to(root.parent)}:{p.stat().st_size}:{p.stat().st_mtime_ns}" for p in files)


def _link(target: Path, link: Path) -> None:
    """Make ``link`` point at ``target`` (a symlink, replaced atomically if it exists)."""
    link.parent.mkdir(parents=True, exist_ok=True)
    if link.is_symlink() and os.readlink(link) == str(target.resolve()):
        return
    if link.exists() and not link.is_symlink():
        raise ConfigError(f"{link} exists and is not a link to {target}; remove it or use another --run-dir")
    tmp = link.with_name(f".{link.name}.tmp")
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(target.resolve(), target_is_directory=True)
    os.replace(tmp, link)


#: Training settings that do not change what a training learns (kept out of stage keys).
_BOOKKEEPING = ("progress", "log_every", "checkpoint_every", "keep_last", "num_workers", "cache_latents", "per_task")


def _train_fingerprint(task: str, config) -> str:
    """The training settings ``task`` really uses: ``train`` with its ``per_task`` entry applied."""
    import hashlib
    import json

    data = config.train.for_task(task).model_dump(mode="json")
    data = {k: v for k, v in data.items() if k not in _BOOKKEEPING}
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def _autoencoder_fingerprint(config) -> str:
    """The autoencoder's inputs: its training settings and the generator fields it is built from.

    The diffusion fields (schedule, prediction type, ...) and the denoiser-only fields (width, depth,
    first_frame_pixels, ...) do not change the autoencoder, so changing them reuses the trained one.
    """
    import hashlib
    import json

    from cogrobot.models.latent_diffusion import DiffusionConfig

    denoiser_only = set(DiffusionConfig.model_fields) | {
        "hidden_size",
        "depth",
        "heads",
        "mlp_ratio",
        "patch_size",
        "first_frame_pixels",
    }
    gen = config.generator
    params = {k: v for k, v in (gen.params or {}).items() if k not in denoiser_only} if gen is not None else {}
    text = json.dumps({"type": gen.type if gen else None, "params": params}, sort_keys=True, default=str)
    return hashlib.sha256(f"{text}|{_train_fingerprint('autoencoder', config)}".encode()).hexdigest()[:16]


def _attach(ctx, run_dir: Path, *tasks: str) -> None:
    """Link the trained models of shared upstream stages into ``run_dir/train/`` (reused or fresh)."""
    for task in tasks:
        if task in ctx.results:
            _link(Path(ctx.results[task]["dir"]), run_dir / "train" / task)


def _train(task: str, ctx, run_dir: Path) -> dict:
    from cogrobot.train.state import latest
    from cogrobot.train.tasks import task_dir, train

    resume = latest(task_dir(run_dir, task) / "checkpoints") is not None  # a killed run continues
    data_dir = ctx.results["prepare"]["out"]
    summary = train(task, ctx.config, run_dir, data_dir, resume=resume, registry=ctx.registry, log=ctx.log)
    return {"task": task, "dir": str(task_dir(run_dir, task)), **summary}


# ------------------------------------------------------------------------------------------ stages
def stage_episodes(ctx, out: Path) -> dict:
    ep = ctx.config.episodes
    if ep.source == "simulate":
        from cogrobot.sim.demos import generate_demos

        if ctx.config.simulator is None:
            raise ConfigError("episodes.source is 'simulate' but the config has no simulator; set --simulator NAME")
        sim = ctx.registry.build("simulator", ctx.config.simulator.type, ctx.config.simulator.params)
        try:
            summary = generate_demos(sim, ep.count, out, first_seed=ep.first_seed)
        finally:
            sim.close()
        if summary["successes"] < 2:
            raise DataError(f"{out}: the expert succeeded {summary['successes']} times in {summary['attempts']} tries")
        return {"episodes_dir": str(out), **summary}
    if not ep.path:
        raise ConfigError(f"episodes.source is '{ep.source}' but episodes.path is not set")
    if ep.source == "import":
        from cogrobot.data.importers import import_episodes

        return {"episodes_dir": str(out), **import_episodes(ep.path, ep.format, out, camera=ep.camera)}
    from cogrobot.data.episodes import list_episodes

    found = list_episodes(ep.path)
    if not found:
        raise DataError(f"{ep.path}: no episode files (*.hdf5) found")
    return {"episodes_dir": str(Path(ep.path).resolve()), "episodes": len(found)}


def stage_prepare(ctx, out: Path) -> dict:
    from cogrobot.data.prepare import prepare_dataset

    flow = ctx.config.flow.model_dump() if ctx.config.flow is not None else "dis"
    summary = prepare_dataset(ctx.results["episodes"]["episodes_dir"], out, ctx.config.data, flow)
    return {"out": str(out), **{k: v for k, v in summary.items() if isinstance(v, (int, float, str, dict, list))}}


def stage_autoencoder(ctx, out: Path) -> dict:
    return _train("autoencoder", ctx, out)


def stage_text_to_flow(ctx, out: Path) -> dict:
    _attach(ctx, out, "autoencoder")
    return _train("text-to-flow", ctx, out)


def stage_video(ctx, out: Path) -> dict:
    task = "flow-to-video" if conditioner_uses_flow(ctx.config, ctx.registry) else "sft"
    _attach(ctx, ctx.run_dir, "autoencoder", "text-to-flow")
    return _train(task, ctx, ctx.run_dir)


def evenly_spaced(n_total: int, n: int) -> list[int]:
    """Up to ``n`` distinct indices of ``range(n_total)``, evenly spaced from the first to the last."""
    return sorted({int(round(x)) for x in np.linspace(0, n_total - 1, min(n, n_total))})


def score_video_run(
    run_dir, data_dir, *, clips: int, seed: int, steps: int, eval_config=None, keep_samples: int = 0
) -> tuple[dict, dict, str]:
    """Generate ``clips`` evenly spaced validation clips of ``data_dir`` with ``run_dir``'s models; score them.

    Clip i is planned with noise seed ``seed + i``. Returns the metrics dict, the first
    ``keep_samples`` clips' arrays (ids, text, gt, gt_flow, gen_flow, pred) and the video task.
    """
    import torch

    from cogrobot.control.planner import VideoPlanner, to_uint8
    from cogrobot.data.dataset import PreparedDataset
    from cogrobot.data.store import load_normalizer
    from cogrobot.eval.evaluate import VideoEvaluator
    from cogrobot.train.predict import load_run

    val = PreparedDataset(data_dir, "val")
    if len(val) == 0:
        raise DataError(f"{data_dir}: the validation split has no clips; raise data.val_fraction or add episodes")
    models = load_run(run_dir)
    if models["video"] is None:
        raise ConfigError(f"{run_dir}: no video model (train/flow-to-video or train/sft) to score")
    planner = VideoPlanner(models["text_encoder"], models["video"], models["flow"], steps=steps)
    norm = load_normalizer(data_dir)
    evaluator = VideoEvaluator(eval_config)
    keep = {k: [] for k in ("ids", "text", "gt", "gt_flow", "gen_flow", "pred")}
    for n, i in enumerate(evenly_spaced(len(val), clips)):
        item = val[i]
        gt, gt_flow = to_uint8(item["video"][None]), to_uint8(item["flow_video"][None])  # (F, H, W, 3) uint8
        planner.reset(seed + i, None)
        plan = planner.plan(gt[0], item["instruction"], 0)
        mag = float(item["flow_max_mag"])
        flow_gt = norm.decode(gt_flow, mag)[None]
        flow_pred = norm.decode(plan.flow_video, mag)[None] if plan.flow_video is not None else None
        cid = f"{item['episode']}@{item['start']}"
        chw = lambda v: np.moveaxis(v, -1, -3)[None]  # noqa: E731  (F, H, W, 3) -> (1, F, 3, H, W)
        oracle = None
        if models["video"].uses_flow:  # the same clip from the ground-truth flow: what perfect flow would give
            oracle = chw(planner.video_from_flow(gt[0], item["instruction"], gt_flow))
        recon = None
        if hasattr(models["video"], "encode") and hasattr(models["video"], "decode"):
            with torch.no_grad():
                recon = to_uint8(models["video"].decode(models["video"].encode(item["video"][None])))
            recon = chw(recon)
        evaluator.update(
            chw(plan.frames), chw(gt), flow_pred, flow_gt, [cid], pred_from_gt_flow=oracle, reconstruction=recon
        )
        if n < keep_samples:
            for k, v in zip(keep, (cid, item["instruction"], gt, gt_flow, plan.flow_video, plan.frames)):
                keep[k].append(v)
    return evaluator.result(), keep, models["video_task"]


def stage_evaluate(ctx, out: Path) -> dict:
    """Generate every chosen validation clip from its first frame and instruction; score it."""
    from cogrobot.eval.evaluate import write_metrics

    data_dir = ctx.results["prepare"]["out"]
    _attach(ctx, ctx.run_dir, "autoencoder", "text-to-flow")
    s = ctx.config.sampling
    result, keep, video_task = score_video_run(
        ctx.run_dir,
        data_dir,
        clips=s.clips,
        seed=ctx.config.seed,
        steps=s.steps,
        eval_config=ctx.config.eval,
        keep_samples=s.report_samples,
    )
    write_metrics(ctx.run_dir, result)
    arrays = {
        f"{k}_{j}": v for k in ("gt", "gt_flow", "gen_flow", "pred") for j, v in enumerate(keep[k]) if v is not None
    }
    np.savez_compressed(out / "samples.npz", **arrays)
    summary = {"clips": len(result["clips"]), "ids": keep["ids"], "text": keep["text"], "video_task": video_task}
    for name, entry in result.get("metrics", {}).items():
        summary[name] = entry.get("mean", entry.get("value"))
    return summary


def stage_report(ctx, out: Path) -> dict:
    import json

    from cogrobot.eval.report import Sample, write_report

    ev = ctx.results["evaluate"]
    arrays = np.load(ctx.outputs["evaluate"] / "samples.npz")
    samples = [
        Sample(cid, arrays[f"gt_{j}"], arrays[f"gt_flow_{j}"], arrays.get(f"gen_flow_{j}"), arrays[f"pred_{j}"], text)
        for j, (cid, text) in enumerate(zip(ev["ids"], ev["text"]))
    ]
    metrics = json.loads((ctx.run_dir / "metrics.json").read_text())
    path = write_report(ctx.run_dir, ctx.config.to_yaml(), ctx.run_dir, metrics, samples)
    return {"report": str(path)}


def _has_episodes(config) -> bool:
    return config.episodes.source != "simulate" or config.simulator is not None


def _trains_video(config) -> bool:
    return _has_episodes(config) and config.generator is not None


def _has_trainable_autoencoder(config) -> bool:
    from cogrobot.registry import get_registry

    if not _trains_video(config):
        return False
    return getattr(get_registry().get("generator", config.generator.type), "autoencoder_trainable", False)


def _uses_flow(config) -> bool:
    from cogrobot.registry import get_registry

    return _trains_video(config) and conditioner_uses_flow(config, get_registry())


def video_stages():
    """The stages of the video experiment, in order (see the module docstring)."""
    from cogrobot.pipeline import Stage

    def shared(name, fn, reads, after, enabled, **kw):
        return Stage(name, fn, reads=reads, after=after, enabled=enabled, shared=True, **kw)

    return [
        shared(
            "episodes", stage_episodes, ("episodes", "simulator"), (), _has_episodes, fingerprint=_folder_fingerprint
        ),
        shared("prepare", stage_prepare, ("data", "flow"), ("episodes",), _has_episodes),
        shared(
            "autoencoder",
            stage_autoencoder,
            ("seed",),
            ("prepare",),
            _has_trainable_autoencoder,
            fingerprint=_autoencoder_fingerprint,
        ),
        shared(
            "text-to-flow",
            stage_text_to_flow,
            ("generator", "text_encoder", "seed"),
            ("prepare", "autoencoder"),
            _uses_flow,
            fingerprint=lambda config: _train_fingerprint("text-to-flow", config),
        ),
        Stage(
            "video",
            stage_video,
            reads=("generator", "text_encoder", "conditioner", "seed"),
            after=("prepare", "autoencoder", "text-to-flow"),
            enabled=_trains_video,
            fingerprint=lambda config: _train_fingerprint("flow-to-video" if _uses_flow(config) else "sft", config),
        ),
        Stage("evaluate", stage_evaluate, reads=("sampling", "eval"), after=("video",), enabled=_trains_video),
        Stage("report", stage_report, reads=(), after=("evaluate",), enabled=_trains_video),
    ]
