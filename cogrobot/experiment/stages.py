"""The stages of ``cogrobot run``: build, then the video experiment.

build -> episodes -> prepare -> autoencoder -> text-to-flow -> video (flow-to-video, or sft when the
conditioner is ``none``) -> evaluate -> report. Episodes, prepare, the autoencoder and text-to-flow are
*shared*: their outputs live in ``<output_dir>/cache`` keyed by what they read, so the variants of an
ablation (which differ in the conditioner only) make the data, the autoencoder and the text-to-flow
model once. Every component comes from the run's :class:`~cogrobot.assembler.Assembler`.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from cogrobot.assembler import Assembler
from cogrobot.config import RunConfig
from cogrobot.config.run import without_added
from cogrobot.core.errors import ConfigError, DataError
from cogrobot.experiment.pipeline import RunContext, Stage, run_pipeline
from cogrobot.rundir import RunDir


def _hash(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _folder_fingerprint(assembler: Assembler) -> str:
    """Names, sizes and modification times of a folder source, so edited files redo the stages."""
    ep = assembler.config.episodes
    if ep.source == "simulate" or not ep.path or not Path(ep.path).exists():
        return ""
    root = Path(ep.path)
    files = sorted(p for p in ([root] if root.is_file() else root.rglob("*")) if p.is_file())
    return "|".join(f"{p.relative_to(root.parent)}:{p.stat().st_size}:{p.stat().st_mtime_ns}" for p in files)


def _needs_geometry(assembler: Assembler) -> bool:
    """Whether the run's flow source reads recorded scene geometry (``exact``): its demos must record it."""
    return assembler.cls("flow").from_geometry if assembler.config.flow is not None else False


def _episodes_fingerprint(assembler: Assembler) -> str:
    """The episodes' inputs beyond their config: the files of a folder source, and whether demos record geometry."""
    return f"{_folder_fingerprint(assembler)}|geometry={_needs_geometry(assembler)}"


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


def _train_fingerprint(task: str, config: RunConfig) -> str:
    """The training settings ``task`` really uses: ``train`` with its ``per_task`` entry applied, and, when held-out
    scores pick its weights (``eval_every``), how they sample: the DDIM steps and (when it applies) the compositing
    threshold."""
    from cogrobot.train.validation import validation_static_px, validation_steps

    data = without_added(config.train.for_task(task).model_dump(mode="json"), "train")
    data = {k: v for k, v in data.items() if k not in _BOOKKEEPING}
    if data.get("eval_every"):
        steps, static_px = validation_steps(task, config.sampling), validation_static_px(task, config.sampling)
        if steps is not None:
            data["validation_steps"] = steps
        if static_px > 0:  # absent at 0, so keys made before held-out scores composited stay themselves
            data["validation_static_px"] = static_px
    return _hash(json.dumps(data, sort_keys=True))


def _autoencoder_fingerprint(assembler: Assembler) -> str:
    """The autoencoder's inputs: its training settings and the generator fields it is built from.

    The generator says which of its fields those are (``autoencoder_config``): changing the diffusion or
    denoiser-only fields reuses the trained autoencoder.
    """
    cls = assembler.cls("generator")
    fields = cls.autoencoder_config(cls.parse_config(assembler.config.generator.params))
    text = json.dumps({"type": cls.name, "params": fields}, sort_keys=True, default=str)
    return _hash(f"{text}|{_train_fingerprint('autoencoder', assembler.config)}")


def _attach(ctx: RunContext, run: RunDir, *tasks: str) -> None:
    """Link the trained models of shared upstream stages into ``run``'s ``train/`` (reused or fresh)."""
    for task in tasks:
        if task in ctx.results:
            _link(Path(ctx.results[task]["dir"]), run.training(task).root)


def _train(task: str, ctx: RunContext, run: RunDir) -> dict:
    from cogrobot.train.state import latest
    from cogrobot.train.tasks import train

    checkpoints = run.training(task).checkpoints
    if ctx.restart and latest(checkpoints) is not None:  # made from the inputs that have changed since
        ctx.log(f"[{task}] an earlier stage ran again: starting over, not resuming {checkpoints}")
        shutil.rmtree(checkpoints)
    resume = latest(checkpoints) is not None  # a killed run continues
    data_dir = ctx.results["prepare"]["out"]
    summary = train(task, ctx.assembler, run, data_dir, resume=resume, log=ctx.log)
    return {"task": task, "dir": str(run.training(task).root), **summary}


def stage_build(ctx: RunContext, out: Path) -> dict:
    """Build every configured component once (the later stages use these) and record what was built."""
    rows = {}
    for slot, obj in ctx.assembler.build_all().items():
        n = sum(p.numel() for p in obj.parameters()) if hasattr(obj, "parameters") else 0
        rows[slot] = {"type": obj.name, "class": f"{type(obj).__module__}.{type(obj).__qualname__}", "parameters": n}
    return {"components": rows}


# ------------------------------------------------------------------------------------------ stages
def stage_episodes(ctx: RunContext, out: Path) -> dict:
    ep = ctx.config.episodes
    if ep.source == "simulate":
        from cogrobot.sim.demos import generate_demos

        if ctx.config.simulator is None:
            raise ConfigError("episodes.source is 'simulate' but the config has no simulator; set --simulator NAME")
        geometry = _needs_geometry(ctx.assembler)  # an exact-flow run records the scene geometry too
        summary = generate_demos(ctx.assembler.simulator(), ep.count, out, first_seed=ep.first_seed, geometry=geometry)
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


def stage_prepare(ctx: RunContext, out: Path) -> dict:
    from cogrobot.data.prepare import prepare_dataset

    summary = prepare_dataset(ctx.results["episodes"]["episodes_dir"], out, ctx.config.data, ctx.assembler.flow())
    for w in summary.get("warnings", []):
        ctx.log(f"[prepare] warning: {w}")
    return {"out": str(out), **{k: v for k, v in summary.items() if isinstance(v, (int, float, str, dict, list))}}


def _train_shared(task: str, ctx: RunContext, out: Path) -> dict:
    """Train ``task`` in the shared stage's folder ``out``, linked into the run's ``train/`` before it starts, so
    the run shows the training while it trains (``cogrobot train curves RUN``, TensorBoard on ``RUN/train``)."""
    shared = RunDir(out).training(task).root
    shared.mkdir(parents=True, exist_ok=True)
    _link(shared, ctx.run.training(task).root)
    return _train(task, ctx, RunDir(out))


def stage_autoencoder(ctx: RunContext, out: Path) -> dict:
    return _train_shared("autoencoder", ctx, out)


def stage_text_to_flow(ctx: RunContext, out: Path) -> dict:
    _attach(ctx, RunDir(out), "autoencoder")
    return _train_shared("text-to-flow", ctx, out)


def stage_video(ctx: RunContext, out: Path) -> dict:
    _attach(ctx, ctx.run, "autoencoder", "text-to-flow")
    return _train(ctx.assembler.video_task, ctx, ctx.run)


def stage_evaluate(ctx: RunContext, out: Path) -> dict:
    """Generate every chosen validation clip from its first frame and instruction; score it."""
    from cogrobot.eval.evaluate import write_metrics
    from cogrobot.experiment.scoring import score_video_run

    data_dir = ctx.results["prepare"]["out"]
    _attach(ctx, ctx.run, "autoencoder", "text-to-flow")
    s = ctx.config.sampling
    result, keep, video_task = score_video_run(
        ctx.run,
        data_dir,
        ctx.registry,
        assembler=ctx.assembler,
        clips=s.clips,
        seed=ctx.config.seed,
        sampling=s,
        eval_config=ctx.config.eval,
        keep_samples=s.report_samples,
    )
    write_metrics(result, ctx.run.metrics_file, ctx.run.metrics_table)
    arrays = {
        f"{k}_{j}": v for k in ("gt", "gt_flow", "gen_flow", "pred") for j, v in enumerate(keep[k]) if v is not None
    }
    np.savez_compressed(out / "samples.npz", **arrays)
    summary = {"clips": len(result["clips"]), "ids": keep["ids"], "text": keep["text"], "video_task": video_task}
    for name, entry in result.get("metrics", {}).items():
        summary[name] = entry.get("mean", entry.get("value"))
    return summary


def stage_report(ctx: RunContext, out: Path) -> dict:
    from cogrobot.eval.report import Sample, write_report
    from cogrobot.train.curves import curve

    ev = ctx.results["evaluate"]
    arrays = np.load(ctx.outputs["evaluate"] / "samples.npz")
    samples = [
        Sample(cid, arrays[f"gt_{j}"], arrays[f"gt_flow_{j}"], arrays.get(f"gen_flow_{j}"), arrays[f"pred_{j}"], text)
        for j, (cid, text) in enumerate(zip(ev["ids"], ev["text"]))
    ]
    metrics = json.loads(ctx.run.metrics_file.read_text())
    logs = ctx.run.training_logs()
    held_out = {t: curve(ctx.run.training(t).root) for t in logs if ctx.run.training(t).val_file.is_file()}
    path = write_report(ctx.run.report_file, ctx.config.to_yaml(), logs, metrics, samples, held_out=held_out)
    return {"report": str(path)}


def _video_outputs(ctx: RunContext, out: Path) -> list[Path]:
    """The video training's folder and the upstream models linked into the run (a moved cache shows)."""
    linked = [ctx.run.training(task).model for task in ("autoencoder", "text-to-flow") if task in ctx.results]
    return [ctx.run.training(ctx.assembler.video_task).root, *linked]


def _has_episodes(assembler: Assembler) -> bool:
    return assembler.config.episodes.source != "simulate" or assembler.config.simulator is not None


def _trains_video(assembler: Assembler) -> bool:
    return _has_episodes(assembler) and assembler.config.generator is not None


def _trains_autoencoder(assembler: Assembler) -> bool:
    return _trains_video(assembler) and assembler.trains_autoencoder


def _uses_flow(assembler: Assembler) -> bool:
    return _trains_video(assembler) and assembler.uses_flow


def _steps(task: str, assembler: Assembler) -> int:
    """The optimiser steps ``task`` is configured to train for."""
    return assembler.config.train.for_task(task).steps


def default_stages() -> list[Stage]:
    """The stages of ``cogrobot run``, in order (see the module docstring)."""

    def shared(name, fn, reads, after, enabled, **kw):
        return Stage(name, fn, reads=reads, after=after, enabled=enabled, shared=True, **kw)

    return [
        Stage(
            "build",
            stage_build,
            reads=tuple(s for s in RunConfig.model_fields if s not in ("name", "output_dir")),
            after=(),
            outputs=lambda ctx, out: [],
        ),
        shared(
            "episodes", stage_episodes, ("episodes", "simulator"), (), _has_episodes, fingerprint=_episodes_fingerprint
        ),
        shared("prepare", stage_prepare, ("data", "flow"), ("episodes",), _has_episodes),
        shared(
            "autoencoder",
            stage_autoencoder,
            ("seed",),
            ("prepare",),
            _trains_autoencoder,
            fingerprint=_autoencoder_fingerprint,
            steps=lambda assembler: _steps("autoencoder", assembler),
        ),
        shared(
            "text-to-flow",
            stage_text_to_flow,
            ("generator", "text_encoder", "seed"),
            ("prepare", "autoencoder"),
            _uses_flow,
            fingerprint=lambda assembler: _train_fingerprint("text-to-flow", assembler.config),
            steps=lambda assembler: _steps("text-to-flow", assembler),
        ),
        Stage(
            "video",
            stage_video,
            reads=("generator", "text_encoder", "conditioner", "seed"),
            after=("prepare", "autoencoder", "text-to-flow"),
            enabled=_trains_video,
            fingerprint=lambda assembler: _train_fingerprint(assembler.video_task, assembler.config),
            outputs=_video_outputs,
            steps=lambda assembler: _steps(assembler.video_task, assembler),
        ),
        Stage(
            "evaluate",
            stage_evaluate,
            reads=("sampling", "eval"),
            after=("video",),
            enabled=_trains_video,
            outputs=lambda ctx, out: [out, ctx.run.metrics_file, ctx.run.metrics_table],
        ),
        Stage(
            "report",
            stage_report,
            reads=(),
            after=("evaluate",),
            enabled=_trains_video,
            outputs=lambda ctx, out: [ctx.run.report_file],
        ),
    ]


def run_experiment(
    config: RunConfig, run_dir=None, *, registry, force: bool = False, plan: bool = False, planned=None, log=print
) -> RunContext:
    """``cogrobot run``: the stages above over ``run_dir`` (default ``<output_dir>/<name>``); ``plan``: only say
    which stages would be reused and which would run (:func:`~cogrobot.experiment.pipeline.run_pipeline`)."""
    stages = default_stages()
    return run_pipeline(
        config, run_dir, registry=registry, stages=stages, force=force, plan=plan, planned=planned, log=log
    )
