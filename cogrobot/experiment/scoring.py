"""Scoring trained video runs on their validation clips: the evaluate stage, ``cogrobot eval-video`` and
``cogrobot eval-flow`` share this code, so a run trained stage by stage is scored as ``cogrobot run``
scores its own.

- :func:`score_video_run`: plan each clip from its first frame and instruction (text-to-flow then
  flow-to-video, or SFT) and score PSNR/SSIM/LPIPS/FVD, flow EPE, a still frame, the autoencoder's
  ceiling and, with flow, the clip from the ground-truth flow.
- :func:`score_flow_run`: the end-point error of the generated flow against the ground truth, against
  predicting zero flow, and the autoencoder's own floor; :func:`write_flow_preview` pictures it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cogrobot import media, runtime
from cogrobot.core import LatentVideoGenerator
from cogrobot.core.errors import ConfigError, DataError
from cogrobot.data.dataset import PreparedDataset, to_uint8
from cogrobot.data.store import FlowNormalizer, load_normalizer, read_manifest, require_history
from cogrobot.rundir import RunDir
from cogrobot.train.validation import clip_epe, evenly_spaced, flow_of, sample_clip, spread_over_episodes


def _data_normalizer(models, data_dir) -> FlowNormalizer:
    """``data_dir``'s flow normaliser, which must draw flow on the wheel the models learnt (a DataError if not);
    its clips must carry the frame history text-to-flow takes, if it takes one (a DataError if not)."""
    norm = load_normalizer(data_dir)
    FlowNormalizer.from_dict(models.normalizer, "the run's training data").require_same_wheel(norm, str(data_dir))
    if models.flow is not None:
        what, k = "the run's text-to-flow model (data.history_frames)", models.flow.history_frames
        require_history(data_dir, read_manifest(data_dir), k, models.config.data.interval, what)
    return norm


@dataclass(frozen=True)
class PredictionUnits:
    """How a model's generated flow videos decode to pixels: its normaliser and the max_mag to decode with."""

    normalizer: FlowNormalizer
    max_mag: float | None  # None: each clip's own

    def mag(self, clip_mag: float) -> float:
        """The max_mag a generated flow video of a clip whose data max_mag is ``clip_mag`` decodes with."""
        return clip_mag if self.max_mag is None else self.max_mag

    def redraw(self, video: np.ndarray, clip_mag: float, data: FlowNormalizer) -> np.ndarray:
        """A flow video of the scored data (drawn by ``data`` at ``clip_mag``) drawn as the model reads flow, e.g.
        the ground truth given to flow-to-video; the same array when the two draw alike."""
        own, mag = self.normalizer, self.mag(clip_mag)
        if (own.gamma, own.wheel, mag) == (data.gamma, data.wheel, clip_mag):
            return video
        return own.encode(data.decode(video, clip_mag), mag)


def prediction_units(trained: dict, data: FlowNormalizer) -> PredictionUnits:
    """How a model's generated flow videos decode to pixels.

    ``trained`` is the normaliser of the model's training data (``models.normalizer``). A model trained on one
    scale for the whole dataset draws its flow on that scale whatever data it is scored on (the planner decodes
    it so), so its output is read on its own scale: a model scored on data prepared with another flow source,
    scale or mode (DIS-trained text-to-flow against exact flow) is measured in pixels, not in the other data's
    units. A model trained on per-clip scales ('clip' mode) has no scale of its own: it follows the clip's.
    """
    own = FlowNormalizer.from_dict(trained, "the run's training data")
    if own.mode == "dataset":
        return PredictionUnits(own, own.max_mag)
    return PredictionUnits(data, None)


def _show_history(planner, item: dict) -> None:
    """Show ``planner`` a validation clip's frame history (prepared with the clip) at the steps a plan at the
    clip's start reads, as the closed loop shows it its earlier observations."""
    steps = planner.history_steps(item["start"]).tolist()
    for s, frame in zip(steps, to_uint8(item["history"][None]) if steps else ()):
        planner.observe(frame, s)


def score_video_run(
    run: RunDir,
    data_dir,
    registry,
    *,
    clips: int,
    seed: int,
    steps: int | None = None,
    sampling=None,
    eval_config=None,
    keep_samples: int = 0,
    assembler=None,
    split: str = "val",
) -> tuple[dict, dict, str]:
    """Generate ``clips`` evenly spaced clips of ``data_dir``'s ``split`` (the validation clips) with ``run``'s
    models; score them.

    Clip i is planned with noise seed ``seed + i``, sampled as ``sampling`` (a SamplingConfig; default the
    run's, see :meth:`RunDir.sampling`) with ``steps`` DDIM steps if given. With flow-guided compositing
    (``sampling.static_px``) the scored clip is the composited plan and the scored flow is zero where it
    keeps frame 0; the generator's own frames and text-to-flow's own flow are scored beside them, and the
    ground-truth-flow clip is composited with the ground-truth flow. Returns the metrics dict, the arrays of
    ``keep_samples`` of the clips, from as many episodes as they span (ids, text, gt, gt_flow, gen_flow,
    pred; :func:`~cogrobot.train.validation.spread_over_episodes`) and the video task.
    ``assembler``: the running run's, whose text encoder is reused (see ``RunDir.load_video_models``).
    """
    from cogrobot.control.planner import planner_of
    from cogrobot.eval.evaluate import VideoEvaluator

    val = PreparedDataset(data_dir, split)
    if len(val) == 0:
        raise DataError(f"{data_dir}: the {split} split has no clips; raise data.val_fraction or add episodes")
    models = run.load_video_models(registry, assembler=assembler)
    if models.video is None:
        raise ConfigError(f"{run.root}: no video model (train/flow-to-video or train/sft) to score")
    planner = planner_of(models, steps=steps, sampling=sampling)
    norm = _data_normalizer(models, data_dir)
    units = prediction_units(models.normalizer, norm)
    evaluator = VideoEvaluator(eval_config)
    keep = {k: [] for k in ("ids", "text", "gt", "gt_flow", "gen_flow", "pred")}
    picked = evenly_spaced(len(val), clips)
    shown = set(spread_over_episodes(picked, val.arrays["episode_index"], keep_samples))
    with runtime.compiling(runtime.planned_compile(len(picked))):  # one mode for every clip's plans
        for i in picked:
            item = val[i]
            gt, gt_flow = to_uint8(item["video"][None]), to_uint8(item["flow_video"][None])  # (F, H, W, 3) uint8
            planner.reset(seed + i, None)
            _show_history(planner, item)
            plan = planner.plan(gt[0], item["instruction"], item["start"])
            mag = float(item["flow_max_mag"])
            flow_gt = norm.decode(gt_flow, mag)[None]
            flow_pred = flow_raw = None
            if plan.flow_video is not None:  # with compositing: zero where the plan keeps frame 0
                own, pmag = units.normalizer, units.mag(mag)
                flow_pred = own.decode(planner.static_flow(plan.flow_video), pmag)[None]
                flow_raw = own.decode(plan.flow_video, pmag)[None] if planner.static_px > 0 else None
            cid = f"{item['episode']}@{item['start']}"
            chw = lambda v: np.moveaxis(v, -1, -3)[None]  # noqa: E731  (F, H, W, 3) -> (1, F, 3, H, W)
            oracle = None
            if models.video.uses_flow:  # the same clip from the ground-truth flow: what perfect flow would give
                model_gt = units.redraw(gt_flow, mag, norm)  # on the models' scale, as they read flow
                from_gt = planner.video_from_flow(gt[0], item["instruction"], model_gt)
                oracle = chw(planner.composite(from_gt, gt[0], model_gt))
            recon = None
            if isinstance(models.video, LatentVideoGenerator):
                with torch.no_grad():
                    recon = chw(to_uint8(models.video.decode(models.video.encode(item["video"][None]))))
            generated = chw(plan.generated) if plan.generated is not None else None
            evaluator.update(
                chw(plan.frames),
                chw(gt),
                flow_pred,
                flow_gt,
                [cid],
                pred_from_gt_flow=oracle,
                reconstruction=recon,
                generated=generated,
                flow_generated=flow_raw,
            )
            if i in shown:
                for k, v in zip(keep, (cid, item["instruction"], gt, gt_flow, plan.flow_video, plan.frames)):
                    keep[k].append(v)
    return evaluator.result(), keep, models.video_task


def score_flow_run(
    run: RunDir,
    data_dir,
    registry,
    *,
    split: str = "val",
    clips: int = 0,
    seed: int = 0,
    steps: int = 10,
    preview_clips: int = 0,
) -> tuple[dict, list]:
    """EPE of ``run``'s generated flow on ``clips`` evenly spaced clips of ``split`` (0 = all).

    Clip i is sampled with noise seed ``seed + i``. Returns the result (summaries with 95% t-intervals of
    the EPE, of zero flow, of their paired difference and of the autoencoder floor, and per-clip rows)
    and, for ``preview_clips`` evenly spaced clips, (index, RGB clip, ground-truth flow video,
    generated flow video) as uint8 (F, H, W, 3).
    """
    from cogrobot.eval import metrics as M
    from cogrobot.eval.stats import summarize

    models = run.load_video_models(registry)
    gen, encoder = models.flow, models.text_encoder
    if gen is None:
        raise ConfigError(f"{run.root}: no text-to-flow model (train/text-to-flow/model)")
    ds = PreparedDataset(data_dir, split)
    if len(ds) == 0:
        raise DataError(f"{data_dir}: split '{split}' has no clips")
    norm = _data_normalizer(models, data_dir)
    units = prediction_units(models.normalizer, norm)
    picked = evenly_spaced(len(ds), clips) if clips else list(range(len(ds)))
    shown = {picked[j] for j in evenly_spaced(len(picked), preview_clips)} if preview_clips else set()
    panels = []
    epe, zero, floor, where = [], [], [], []
    with runtime.compiling(runtime.planned_compile(len(picked))):  # one mode for every clip's sample
        for i in picked:
            it = ds[i]
            tokens, mask = encoder.encode([it["instruction"]])
            video = sample_clip(gen, it, tokens, mask, seed=seed + i, steps=steps)  # one noise seed per clip
            mag, gt_video = float(it["flow_max_mag"]), it["flow_video"][None]
            e, z = clip_epe(norm, video, gt_video, mag, units.normalizer, units.mag(mag))
            epe.append(e)
            zero.append(z)
            with torch.no_grad():  # the autoencoder's own error on this flow video: no generator gets below it
                rec = gen.decode(gen.encode(gt_video)).clamp(-1, 1)
            floor.append(float(M.epe_per_clip(flow_of(norm, rec, mag), flow_of(norm, gt_video, mag))[0]))
            where.append((str(it["episode"]), int(it["start"])))
            if i in shown:
                panels.append((i, to_uint8(it["video"][None]), to_uint8(it["flow_video"][None]), to_uint8(video)))
    diff = [a - b for a, b in zip(epe, zero)]
    result = {
        "run": str(run.root),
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
    return result, panels


def write_flow_preview(path: str | Path, panels, per_clip, columns: int = 5, scale: int = 2) -> tuple[Path, Path]:
    """A .png grid (``columns`` evenly spaced frames) and a .gif of every frame, three rows per clip:
    RGB, ground-truth flow, generated flow (``panels`` from :func:`score_flow_run`)."""
    path = Path(path)
    scores = {r["index"]: r for r in per_clip}
    frames = panels[0][1].shape[0]
    cols = np.linspace(0, frames - 1, min(columns, frames)).round().astype(int)
    rows = [[v[c] for c in cols] for _, *videos in panels for v in videos]
    labels = [
        f"clip {i} ({scores[i]['episode']} from frame {scores[i]['start']}): EPE {scores[i]['epe']:.2f} px, "
        f"zero flow {scores[i]['epe_zero_flow']:.2f} px"
        for i, *_ in panels
    ]
    grid = media.write_image(path.with_suffix(".png"), media.tile_images(rows, scale=scale), captions=labels)
    # one GIF frame: clips side by side, rows RGB / ground-truth flow / generated flow, all at frame t
    anim = [media.tile_images([[p[1 + k][t] for p in panels] for k in range(3)], scale=scale) for t in range(frames)]
    return grid, media.write_animation(path.with_suffix(".gif"), np.stack(anim))
