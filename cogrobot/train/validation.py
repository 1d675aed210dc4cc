"""Held-out scores of the generator trainings, on clips of the prepared dataset's validation split.

What each task is scored by (the first name is the metric that picks the best step):

==============  ===================================================================  =============
task            score                                                                better
==============  ===================================================================  =============
autoencoder     ``psnr``: PSNR (dB) of the reconstructed RGB clips; ``psnr_flow``    higher
text-to-flow    ``epe``: end-point error (px) of the generated flow; ``epe_zero``     lower
flow-to-video   ``psnr``: PSNR (dB) of the clip generated from the ground-truth flow  higher
sft             ``psnr``: PSNR (dB) of the clip generated from frame + text           higher
==============  ===================================================================  =============

Clip ``k`` of the chosen ones is sampled with noise seed ``seed + k`` and the run's own DDIM steps
(:func:`validation_steps`), so a score is a function of the weights alone and the weights it picks are the ones
the run's evaluation samples the same way. With flow-guided compositing (``sampling.static_px`` > 0,
:func:`validation_static_px`) the scores are the evaluation's too: text-to-flow's EPE is of its flow with the
pixels compositing treats as static set to zero (``epe_raw``: as generated), flow-to-video's PSNR of its clip
composited with the ground-truth flow it was given (``psnr_raw``: as generated). Frame 0 is the given
condition and is not scored. The same per-clip functions score a trained run in
:mod:`cogrobot.experiment.scoring`. The scored clips come from the validation episodes that the final
evaluation also uses; closed-loop success is measured on fresh simulator seeds.
"""

from __future__ import annotations

import numpy as np
import torch

from cogrobot import runtime
from cogrobot.data.dataset import PreparedDataset, to_uint8, to_unit
from cogrobot.data.flowviz import keep_static, static_to_white
from cogrobot.data.store import FlowNormalizer
from cogrobot.eval import metrics as M
from cogrobot.train.loop import Validation


def evenly_spaced(n_total: int, n: int) -> list[int]:
    """Up to ``n`` distinct indices of ``range(n_total)``, evenly spaced from the first to the last."""
    return sorted({int(round(x)) for x in np.linspace(0, n_total - 1, min(n, n_total))})


def spread_over_episodes(indices: list[int], episode_of, n: int) -> list[int]:
    """Up to ``n`` of ``indices`` (in their order), taking every episode's first clip before any episode's
    second, and so on: samples shown from as many episodes as there are. ``episode_of[i]``: clip i's episode."""
    seen: dict[int, int] = {}
    ranked = []
    for i in indices:
        e = int(episode_of[i])
        ranked.append((seen.get(e, 0), i))
        seen[e] = seen.get(e, 0) + 1
    chosen = {i for _, i in sorted(ranked)[: max(n, 0)]}
    return [i for i in indices if i in chosen]


def sample_clip(gen, item: dict, text, mask, *, seed: int, steps: int | None = None, condition=None):
    """(1, F, 3, H, W) in [-1, 1]: ``gen``'s video for a dataset item, with noise seed ``seed`` (and the item's
    frame history when ``gen`` takes one)."""
    g = torch.Generator().manual_seed(int(seed))
    history = {"history": item["history"][None]} if gen.history_frames else {}
    return gen.sample(item["first_frame"][None], text, mask, condition, steps=steps, generator=g, **history)


def flow_of(norm: FlowNormalizer, video: torch.Tensor, max_mag: float) -> torch.Tensor:
    """A (1, F, 3, H, W) flow video in [-1, 1] -> (1, F - 1, H, W, 2) flow in pixels."""
    return torch.as_tensor(norm.decode(to_uint8(video), max_mag))[None]


def clip_epe(
    norm: FlowNormalizer,
    pred: torch.Tensor,
    target: torch.Tensor,
    max_mag: float,
    pred_norm: FlowNormalizer | None = None,
    pred_mag: float | None = None,
) -> tuple[float, float]:
    """(EPE of ``pred``, EPE of zero flow) in pixels, both flow videos (1, F, 3, H, W) in [-1, 1]; ``pred`` is
    decoded with ``pred_norm`` / ``pred_mag`` where given (a model trained on another scale), else as ``target``."""
    gt = flow_of(norm, target, max_mag)
    own = flow_of(pred_norm or norm, pred, max_mag if pred_mag is None else pred_mag)
    return float(M.epe_per_clip(own, gt)[0]), float(M.zero_flow_epe_per_clip(gt)[0])


def clip_psnr(pred: torch.Tensor, target: torch.Tensor) -> float:
    """PSNR (dB) over frames 1..F-1 of two (1, F, 3, H, W) clips in [-1, 1]."""
    return float(M.psnr_per_clip((pred[:, 1:].clamp(-1, 1) + 1) / 2, (target[:, 1:] + 1) / 2)[0])


def validation_steps(task: str, sampling) -> int | None:
    """The DDIM steps ``task``'s held-out score samples with, as the run's evaluation samples (``sampling``, a
    SamplingConfig): text-to-flow its ``flow_steps`` (else ``steps``), the video tasks ``steps``; None for the
    autoencoder, which does not sample."""
    if task == "autoencoder":
        return None
    return (sampling.flow_steps or sampling.steps) if task == "text-to-flow" else sampling.steps


def validation_static_px(task: str, sampling) -> float:
    """The flow-guided compositing threshold (px) ``task``'s held-out score applies, as the run's evaluation does
    (``sampling.static_px``): text-to-flow's and flow-to-video's; 0 (none) for the other tasks."""
    return float(sampling.static_px) if task in ("text-to-flow", "flow-to-video") else 0.0


def generator_validation(
    task: str,
    val: PreparedDataset,
    table,
    clips: int,
    seed: int,
    steps: int | None = None,
    static_px: float = 0.0,
) -> Validation | None:
    """The held-out score of ``task`` on ``clips`` evenly spaced clips of ``val`` (None when it has none), each
    sampled with ``steps`` DDIM steps (None: the generator's own ``sample_steps``); ``static_px`` > 0 scores
    text-to-flow and flow-to-video as flow-guided compositing with that threshold shows them (module docstring).

    ``table`` is the task's text table (tokens and mask per instruction id; unused by the autoencoder).
    """
    if len(val) == 0 or clips <= 0:
        return None
    items = [val[i] for i in evenly_spaced(len(val), clips)]
    norm = FlowNormalizer.from_dict(val.normalizer)

    def text(item):
        i = item["instruction_id"]
        return table.tokens[i : i + 1], table.mask[i : i + 1]

    if task == "autoencoder":

        def score(ae):
            rgb = [clip_psnr(ae.decode(ae.encode(it["video"][None])), it["video"][None]) for it in items]
            flow = [clip_psnr(ae.decode(ae.encode(it["flow_video"][None])), it["flow_video"][None]) for it in items]
            return {"psnr": float(np.mean(rgb)), "psnr_flow": float(np.mean(flow))}

        return Validation(score, "psnr", lower_is_better=False)

    if task == "text-to-flow":

        def score(gen):
            epe, zero, raw = [], [], []
            for k, it in enumerate(items):
                video = sample_clip(gen, it, *text(it), seed=seed + k, steps=steps)
                mag = float(it["flow_max_mag"])
                e, z = clip_epe(norm, video, it["flow_video"][None], mag)
                raw.append(e)
                if static_px > 0:  # as compositing shows it: zero where the flow says nothing moves
                    shown = static_to_white(to_uint8(video), static_px, mag, norm.gamma, wheel=norm.wheel)
                    e, _ = clip_epe(norm, to_unit(shown)[None], it["flow_video"][None], mag)
                epe.append(e)
                zero.append(z)
            out = {"epe": float(np.mean(epe)), "epe_zero": float(np.mean(zero))}
            return out | ({"epe_raw": float(np.mean(raw))} if static_px > 0 else {})

        return Validation(one_mode(score, len(items)), "epe")

    composited = static_px > 0 and task == "flow-to-video"

    def score(gen):
        psnr, raw = [], []
        for k, it in enumerate(items):
            cond = it["flow_video"][None] if task == "flow-to-video" else None
            video = sample_clip(gen, it, *text(it), seed=seed + k, steps=steps, condition=cond)
            raw.append(clip_psnr(video, it["video"][None]))
            if composited:  # the known frame where the given flow says nothing moves, as the evaluation shows it
                frames = to_uint8(video)
                frames[0] = to_uint8(it["video"][None])[0]  # the observation itself, as the planner composites
                mag = float(it["flow_max_mag"])
                frames = keep_static(frames, to_uint8(cond), static_px, mag, norm.gamma, wheel=norm.wheel)
                psnr.append(clip_psnr(to_unit(frames)[None], it["video"][None]))
        out = {"psnr": float(np.mean(psnr if composited else raw))}
        return out | ({"psnr_raw": float(np.mean(raw))} if composited else {})

    return Validation(one_mode(score, len(items)), "psnr", lower_is_better=False)


def one_mode(score, samples: int):
    """``score(gen)`` run under one DiT compile mode for its ``samples`` samples
    (:func:`cogrobot.runtime.planned_compile`): a validation's score does not depend on how many samples the model
    drew before it (a resumed training's would differ from an uninterrupted one's)."""

    def scored(gen):
        with runtime.compiling(runtime.planned_compile(samples)):
            return score(gen)

    return scored
