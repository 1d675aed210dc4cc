"""Score generated clips against ground truth, per clip and aggregated, and write ``metrics.json``.

Use :class:`VideoEvaluator` over the validation set in batches (``update`` as often as needed, then
``result``), or :func:`evaluate` for tensors already in memory. The result is a JSON-ready dict::

    {"version": 1, "n_clips": N, "ci_method": ..., "scored_frames": ...,
     "metrics": {"psnr": {"available": true, "mean", "std", "ci_low", "ci_high", "n", "unit", "better"},
                 "lpips": {"available": false, "reason": "..."},
                 "fvd": {"available": true, "value": ..., "n": N, ...}, ...},
     "clips": [{"id": ..., "psnr": ..., "ssim": ..., "lpips": null, "epe": ..., "epe_zero_flow": ...}, ...]}

``psnr_still`` / ``ssim_still`` score the still-frame baseline (every frame a copy of the given first
frame), as ``epe_zero_flow`` scores predicting no motion: a generator must beat them to show it
predicts motion at all, since a static background dominates both metrics.

A metric that could not be computed has ``available: false`` and a one-line reason; its per-clip
values are null. Nothing reports a number from a network without its trained weights.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from cogrobot.config.evaluation import EvalConfig
from cogrobot.eval import metrics as M
from cogrobot.eval.perceptual import MIN_SIZE
from cogrobot.eval.stats import CI_METHOD, summarize
from cogrobot.eval.weights import Unavailable
from cogrobot.io import write_json, write_text

METRICS_VERSION = 2  # 2: psnr_generated and the paired differences
#: name -> (label, unit, "higher"/"lower" is better), in table order.
METRIC_INFO = {
    "psnr": ("PSNR", "dB", "higher"),
    "ssim": ("SSIM", "", "higher"),
    "lpips": ("LPIPS (AlexNet)", "", "lower"),
    "fvd": ("FVD (I3D)", "", "lower"),
    "epe": ("Flow EPE", "px", "lower"),
    "epe_zero_flow": ("Flow EPE, zero-flow baseline", "px", "lower"),
    "psnr_still": ("PSNR, still-frame baseline", "dB", "higher"),
    "ssim_still": ("SSIM, still-frame baseline", "", "higher"),
    "psnr_autoencoder": ("PSNR, autoencoder reconstruction (ceiling)", "dB", "higher"),
    "psnr_gt_flow": ("PSNR, video from ground-truth flow", "dB", "higher"),
    "ssim_gt_flow": ("SSIM, video from ground-truth flow", "", "higher"),
    "psnr_generated": ("PSNR, generator's frames before flow-guided compositing", "dB", "higher"),
    "epe_generated": ("Flow EPE of text-to-flow's own flow, before the static mask", "px", "lower"),
    "psnr_minus_still": ("PSNR minus still-frame PSNR, paired per clip", "dB", "higher"),
    "epe_minus_zero_flow": ("Flow EPE minus zero-flow EPE, paired per clip", "px", "lower"),
}
#: Paired per-clip differences: name -> (metric, baseline); the interval is the difference's own.
PAIRED = {"psnr_minus_still": ("psnr", "psnr_still"), "epe_minus_zero_flow": ("epe", "epe_zero_flow")}
#: Diagnostics that only some runs have (a flow-to-video model, an autoencoder): "n/a" where absent.
NOT_APPLICABLE_WHEN_ABSENT = ("psnr_autoencoder", "psnr_gt_flow", "ssim_gt_flow", "psnr_generated", "epe_generated")
PER_CLIP = (
    "psnr",
    "ssim",
    "lpips",
    "epe",
    "epe_zero_flow",
    "psnr_still",
    "ssim_still",
    "psnr_autoencoder",
    "psnr_gt_flow",
    "ssim_gt_flow",
    "psnr_generated",
    "epe_generated",
)


class VideoEvaluator:
    """Accumulates per-clip metrics and I3D features over batches; ``result()`` aggregates them.

    ``lpips_net``/``i3d_net`` may be passed in (already loaded or Unavailable) to share them across
    evaluators; by default they are loaded from ``config.lpips_alexnet`` / ``config.i3d``.
    """

    def __init__(self, config: EvalConfig | None = None, lpips_net=None, i3d_net=None):
        from cogrobot.eval.fvd import load_i3d
        from cogrobot.eval.perceptual import load_lpips

        self.config = config or EvalConfig()
        self.lpips = lpips_net if lpips_net is not None else load_lpips(self.config.lpips_alexnet, self.config.device)
        self.i3d = i3d_net if i3d_net is not None else load_i3d(self.config.i3d, self.config.device)
        self.ids: list[str] = []
        self.values: dict[str, list[float | None]] = {k: [] for k in PER_CLIP}
        self.feats: dict[str, list[np.ndarray]] = {"real": [], "fake": []}
        self.flow_missing = ""

    def update(
        self,
        pred,
        target,
        flow_pred=None,
        flow_gt=None,
        ids: list[str] | None = None,
        pred_from_gt_flow=None,
        reconstruction=None,
        generated=None,
        flow_generated=None,
    ) -> None:
        """Add a batch: videos (B,F,3,H,W) uint8 or float [0,1]; flows (B,F',H,W,2) in pixels, f_{0->i}.

        ``flow_gt`` alone gives the zero-flow baseline; ``flow_pred`` needs ``flow_gt``.
        ``pred_from_gt_flow``: the flow-to-video model's clips sampled from the ground-truth flow
        instead of the generated one (the upper bound a perfect text-to-flow model would give).
        ``reconstruction``: the target passed through the generator's autoencoder (the ceiling of any
        generator that decodes with it). ``generated``: the generator's own frames when ``pred`` is
        their flow-guided composite (see ``cogrobot.control.planner.VideoPlanner.composite``), and
        ``flow_generated`` text-to-flow's own flow when ``flow_pred`` is zero where the composite is static.
        """
        pred, target = M.as_video(pred, "pred"), M.as_video(target, "target")
        first = self.config.score_first_frame
        p, t = M.scored_frames(pred, first), M.scored_frames(target, first)
        b = p.shape[0]
        if ids is not None and len(ids) != b:
            raise ValueError(f"got {len(ids)} ids for {b} clips")
        self.ids.extend(ids if ids is not None else [f"clip{len(self.ids) + i}" for i in range(b)])
        self.values["psnr"].extend(M.psnr_per_clip(p, t).tolist())
        self.values["ssim"].extend(M.ssim_per_clip(p, t).tolist())
        # The still-frame baseline: every frame a copy of the given frame 0 (a model that predicts no motion).
        still = M.scored_frames(target[:, :1].expand_as(target), first)
        self.values["psnr_still"].extend(M.psnr_per_clip(still, t).tolist())
        self.values["ssim_still"].extend(M.ssim_per_clip(still, t).tolist())
        if reconstruction is None:
            self.values["psnr_autoencoder"].extend([None] * b)
        else:
            rec = M.scored_frames(M.as_video(reconstruction, "reconstruction"), first)
            self.values["psnr_autoencoder"].extend(M.psnr_per_clip(rec, t).tolist())
        if generated is None:
            self.values["psnr_generated"].extend([None] * b)
        else:
            g = M.scored_frames(M.as_video(generated, "generated"), first)
            self.values["psnr_generated"].extend(M.psnr_per_clip(g, t).tolist())
        if pred_from_gt_flow is None:
            self.values["psnr_gt_flow"].extend([None] * b)
            self.values["ssim_gt_flow"].extend([None] * b)
        else:
            o = M.scored_frames(M.as_video(pred_from_gt_flow, "pred_from_gt_flow"), first)
            self.values["psnr_gt_flow"].extend(M.psnr_per_clip(o, t).tolist())
            self.values["ssim_gt_flow"].extend(M.ssim_per_clip(o, t).tolist())
        if not isinstance(self.lpips, Unavailable) and min(p.shape[-2:]) < MIN_SIZE:
            self.lpips = Unavailable(
                "lpips", f"frames of {p.shape[-2]}x{p.shape[-1]} are below the {MIN_SIZE}x{MIN_SIZE} AlexNet needs"
            )
        if isinstance(self.lpips, Unavailable):
            self.values["lpips"].extend([None] * b)
        else:
            from cogrobot.eval.perceptual import lpips_per_clip

            self.values["lpips"].extend(lpips_per_clip(self.lpips, p, t, 16 * self.config.batch_size).tolist())
        if not isinstance(self.i3d, Unavailable):
            from cogrobot.eval.fvd import i3d_features

            kw = {"size": self.config.fvd_size, "kind": self.config.fvd_features, "batch_size": self.config.batch_size}
            self.feats["real"].append(i3d_features(self.i3d, t, **kw))
            self.feats["fake"].append(i3d_features(self.i3d, p, **kw))
        self._update_flow(flow_pred, flow_gt, b)
        if flow_generated is None or flow_gt is None:
            self.values["epe_generated"].extend([None] * b)
        else:
            self.values["epe_generated"].extend(M.epe_per_clip(flow_generated, flow_gt).tolist())

    def _update_flow(self, flow_pred, flow_gt, b: int) -> None:
        if flow_pred is not None and flow_gt is None:
            raise ValueError("flow_pred needs flow_gt to score against")
        if flow_gt is None:
            self.flow_missing = "no ground-truth flow given"
            self.values["epe"].extend([None] * b)
            self.values["epe_zero_flow"].extend([None] * b)
            return
        gt = torch.as_tensor(flow_gt)
        if gt.shape[0] != b:
            raise ValueError(f"flow_gt has {gt.shape[0]} clips, the videos {b}")
        self.values["epe_zero_flow"].extend(M.zero_flow_epe_per_clip(gt).tolist())
        if flow_pred is None:
            self.flow_missing = self.flow_missing or "no generated flow given (e.g. an SFT run)"
            self.values["epe"].extend([None] * b)
        else:
            self.values["epe"].extend(M.epe_per_clip(flow_pred, gt).tolist())

    def result(self) -> dict[str, Any]:
        """The metrics dict described in the module docstring."""
        if not self.ids:
            raise ValueError("no clips were added to the evaluator")
        out: dict[str, Any] = {}
        for name in PER_CLIP:
            vals = self.values[name]
            if any(v is None for v in vals):
                if name == "lpips":
                    reason = self.lpips.reason
                elif name in ("psnr_gt_flow", "ssim_gt_flow"):
                    reason = "not a flow-guided run (no flow-to-video model)"
                elif name == "psnr_autoencoder":
                    reason = "no autoencoder reconstruction given"
                elif name in ("psnr_generated", "epe_generated"):
                    reason = "no flow-guided compositing (sampling.static_px = 0, or no flow)"
                else:
                    reason = "no ground-truth flow given" if name == "epe_zero_flow" else self.flow_missing
                partial = not all(v is None for v in vals)
                if partial:
                    reason = f"missing for some clips: {reason}"
                out[name] = {"available": False, "reason": reason}
                if name in NOT_APPLICABLE_WHEN_ABSENT and not partial:
                    out[name]["applicable"] = False  # e.g. ground-truth-flow scores of an SFT run: n/a, not missing
            else:
                out[name] = {"available": True, **summarize(vals)}
        for name, (metric, base) in PAIRED.items():
            if out[metric]["available"] and out[base]["available"]:
                diff = [a - c for a, c in zip(self.values[metric], self.values[base])]
                out[name] = {"available": True, **summarize(diff)}
            else:
                out[name] = {"available": False, "reason": out[metric].get("reason") or out[base].get("reason")}
        out["fvd"] = self._fvd()
        for name, entry in out.items():
            label, unit, better = METRIC_INFO[name]
            entry.update(label=label, unit=unit, better=better)
        first = self.config.score_first_frame
        return {
            "version": METRICS_VERSION,
            "n_clips": len(self.ids),
            "ci_method": CI_METHOD,
            "scored_frames": "all frames" if first else "frames 1..F-1 (frame 0 is the given conditioning frame)",
            "metrics": {k: out[k] for k in METRIC_INFO},
            "clips": [{"id": cid, **{k: self.values[k][i] for k in PER_CLIP}} for i, cid in enumerate(self.ids)],
        }

    def _fvd(self) -> dict[str, Any]:
        if isinstance(self.i3d, Unavailable):
            return {"available": False, "reason": self.i3d.reason}
        from cogrobot.eval.fvd import fvd_from_features

        real, fake = np.concatenate(self.feats["real"]), np.concatenate(self.feats["fake"])
        if len(real) < 2:
            return {"available": False, "reason": f"FVD needs at least 2 clips, got {len(real)}"}
        note = "set metric: one value, no CI" + (
            f"; biased with n={len(real)} < {real.shape[1]} dims" if len(real) <= real.shape[1] else ""
        )
        return {"available": True, "value": fvd_from_features(real, fake), "n": len(real), "note": note}


def evaluate(
    pred, target, config: EvalConfig | None = None, flow_pred=None, flow_gt=None, ids=None, **nets
) -> dict[str, Any]:
    """One-shot :class:`VideoEvaluator`: score in-memory tensors and return the metrics dict."""
    ev = VideoEvaluator(config, **nets)
    ev.update(pred, target, flow_pred, flow_gt, ids)
    return ev.result()


def format_value(entry: dict[str, Any], digits: int = 3) -> str:
    """``mean ± std`` (or the FVD value, or 'unavailable') for tables."""
    if not entry.get("available"):
        return "unavailable"
    if "value" in entry:
        return f"{entry['value']:.1f}"  # FVD: tens to thousands
    if entry.get("std") is None:
        return f"{entry['mean']:.{digits}f}"
    return f"{entry['mean']:.{digits}f} ± {entry['std']:.{digits}f}"


def table_rows(result: dict[str, Any]) -> list[list[str]]:
    """Rows of [metric, value, 95% CI, n, note] for the markdown and HTML tables."""
    rows = []
    for e in result["metrics"].values():
        arrow = "↑" if e["better"] == "higher" else "↓"
        unit = f" ({e['unit']})" if e["unit"] else ""
        label = f"{e['label']}{unit} {arrow}"
        if not e["available"]:
            rows.append([label, "n/a" if e.get("applicable") is False else "unavailable", "", "", e["reason"]])
            continue
        ci = f"[{e['ci_low']:.3f}, {e['ci_high']:.3f}]" if e.get("ci_low") is not None else ""
        rows.append([label, format_value(e), ci, str(e["n"]), e.get("note", "")])
    return rows


def paired(result: dict[str, Any], metric: str, baseline: str, other: dict[str, Any] | None = None):
    """The per-clip difference ``metric - baseline`` summarised (mean, ci_low, ci_high, n), or None.

    Its own entry in ``result`` when it has one (:data:`PAIRED`), else from the per-clip values of
    ``result`` (or, with ``other``, ``result``'s metric against ``other``'s baseline on the clips both
    scored, matched by id); None when a value is missing.
    """
    name = next((k for k, pair in PAIRED.items() if pair == (metric, baseline)), None)
    if other is None and name and result["metrics"].get(name, {}).get("available"):
        return result["metrics"][name]
    diffs = clip_differences(result, metric, baseline, other)
    return None if diffs is None else summarize([d for _, d in diffs])


def clip_differences(result: dict[str, Any], metric: str, baseline: str, other: dict[str, Any] | None = None):
    """[(clip id, ``metric - baseline``)] over ``result``'s clips, the baseline ``result``'s own or, with
    ``other``, ``other``'s on the clip of the same id; None when any clip lacks either value."""
    base = {c["id"]: c.get(baseline) for c in (other or result)["clips"]}
    diffs = [
        (c["id"], c[metric] - base[c["id"]])
        for c in result["clips"]
        if c.get(metric) is not None and base.get(c["id"]) is not None
    ]
    return diffs if diffs and len(diffs) == len(result["clips"]) else None


def paired_over_seeds(pairs: list[tuple[dict[str, Any], dict[str, Any]]], metric: str):
    """The per-clip difference in ``metric`` of runs against their twins, averaged over the seeds, then
    summarised over the clips (mean, ci_low, ci_high, n): the comparison of several training seeds scored on
    one set of clips, with the clip the unit, as :func:`paired` is for one. ``pairs``: (a run's result, its
    twin's) per seed, clips matched by id; None when a clip lacks a value or the seeds scored other clips."""
    per_seed = []
    for result, twin in pairs:
        diffs = clip_differences(result, metric, metric, twin)
        if diffs is None:
            return None
        per_seed.append(dict(diffs))
    if not per_seed or any(d.keys() != per_seed[0].keys() for d in per_seed):
        return None
    return summarize([float(np.mean([d[i] for d in per_seed])) for i in sorted(per_seed[0])])


#: The baselines a video run is compared with: (its metric, the baseline's, what the baseline is).
BASELINES = (
    ("psnr", "psnr_still", "copying the first frame"),
    ("epe", "epe_zero_flow", "predicting no motion"),
    ("psnr", "psnr_autoencoder", "the autoencoder's reconstruction of the true clip (the ceiling)"),
    ("psnr", "psnr_gt_flow", "the same model given the ground-truth flow"),
)


def verdict(subject: str, baseline: str, diff: dict[str, Any], unit: str, better: str, label: str = "") -> str:
    """One plain sentence: does ``subject`` beat ``baseline``, from the paired difference ``diff``?

    It beats the baseline when the paired 95% interval of the difference lies on the metric's better
    side of zero, does not when it lies on the worse side, and ties when it holds zero. A unitless
    metric (SSIM, LPIPS) is named by its ``label`` and given to three decimals.
    """
    sign = 1 if better == "higher" else -1
    gain, lo, hi = sign * diff["mean"], diff.get("ci_low"), diff.get("ci_high")
    error = unit == "px"  # an end-point error: less is better
    digits, unit = (2, unit) if unit else (3, label)

    def num(x: float) -> str:
        return f"{x:.{digits}f}"

    def amount(x: float, good: bool) -> str:
        if error:
            return f"{num(x)} px {'less' if good else 'more'} end-point error"
        return f"{num(x)} {unit} {'better' if good else 'worse'}"

    if lo is None:
        return (
            f"{subject}: {amount(abs(gain), gain > 0)} than {baseline} on its one clip; one clip gives no "
            "interval, so this does not show that it beats it."
        )
    lo, hi = sorted((sign * lo, sign * hi))  # the interval of the gain
    if lo > 0:
        by = f"{num(gain)} px of end-point error" if error else f"{num(gain)} {unit}"
        return f"{subject} beats {baseline} by {by} (paired 95% interval {num(lo)} to {num(hi)})."
    if hi < 0:
        return (
            f"{subject} does not beat {baseline}: {amount(-gain, False)} "
            f"(paired 95% interval {num(-hi)} to {num(-lo)})."
        )
    a, b = (lo, hi) if gain >= 0 else (-hi, -lo)
    interval = f"the paired 95% interval ({num(a)} to {num(b)}) includes zero"
    return f"{subject} ties with {baseline}: {amount(abs(gain), gain >= 0)}, but {interval}."


#: The metrics a flow-guided run is compared with its SFT twin on (each where both runs scored it).
SFT_METRICS = ("psnr", "ssim", "lpips")
SFT_TWIN = "SFT video (the same generator without flow)"


def baseline_sentences(result: dict[str, Any], sft: dict[str, Any] | None = None) -> list[str]:
    """One sentence per baseline with numbers in ``result`` (still frame, zero flow, autoencoder ceiling,
    ground-truth flow), and against ``sft`` (an SFT run's result on the same clips) when given: one per
    metric of :data:`SFT_METRICS` both scored, after the others."""

    def available(res: dict[str, Any], name: str) -> bool:  # an older metrics.json may lack a metric
        return bool(res["metrics"].get(name, {}).get("available"))

    m = result["metrics"]
    video = "Flow-guided video" if available(result, "psnr_gt_flow") or available(result, "epe") else "SFT video"
    out = []
    comparisons = [(metric, base, what, None) for metric, base, what in BASELINES]
    if sft is not None:
        comparisons += [(metric, metric, SFT_TWIN, sft) for metric in SFT_METRICS]
    for metric, base, what, other in comparisons:
        if not available(result, metric) or not available(other or result, base):
            continue
        diff = paired(result, metric, base, other)
        if diff is not None:
            subject = "Text-to-flow's flow" if metric == "epe" else video
            info = m[metric]
            out.append(verdict(subject, what, diff, info["unit"], info["better"], info.get("label", metric)))
    return out


def markdown_table(result: dict[str, Any]) -> str:
    """The metric table as GitHub markdown, with the CI method and scored frames underneath, then one
    sentence per baseline (:func:`baseline_sentences`)."""
    lines = ["| Metric | Mean ± std | 95% CI | n | Note |", "|---|---|---|---|---|"]
    lines += ["| " + " | ".join(r) + " |" for r in table_rows(result)]
    lines += ["", f"CI: {result['ci_method']}. Scored: {result['scored_frames']}."]
    sentences = baseline_sentences(result)
    if sentences:
        lines += ["", *(f"- {line}" for line in sentences)]
    return "\n".join(lines) + "\n"


def write_metrics(result: dict[str, Any], json_path: str | Path, table_path: str | Path) -> Path:
    """Write ``result`` as JSON and its markdown table (each atomically); returns the JSON path."""
    write_json(json_path, result)
    write_text(table_path, markdown_table(result))
    return Path(json_path)
