"""``report.html``: one self-contained page per run that opens from disk with no network.

Sections: one sentence per baseline saying whether the model beats it, the metric table (with per-clip
values), loss curves (matplotlib, from the JSONL logs of every training, one panel per stage), held-out
scores per training where they were scored,
side-by-side animations per validation sample (ground truth | ground-truth flow | generated flow |
predicted video), optional policy rollouts (issue 7: any list of :class:`Animation`) and the
config YAML. Every image is an embedded ``data:`` URI (PNG plots, animated GIFs); the page has no
scripts and no external links.
"""

from __future__ import annotations

import base64
import datetime as dt
import html
import io
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cogrobot.eval.animate import Animation, side_by_side
from cogrobot.eval.evaluate import PER_CLIP, baseline_sentences, table_rows
from cogrobot.io import read_jsonl, write_text
from cogrobot.media import gif_bytes

SAMPLE_LABELS = ("ground truth", "ground-truth flow", "generated flow", "predicted video")


@dataclass
class Sample:
    """One validation clip for the report. Videos as in :mod:`cogrobot.eval.animate`: (F,3,H,W) or
    (F,H,W,3), uint8 or float [0, 1]; the flows are colour-wheel flow *videos*. None = not produced
    (an SFT run has no generated flow)."""

    id: str
    ground_truth: Any
    gt_flow: Any
    generated_flow: Any
    predicted: Any
    text: str = ""

    def animation(self, fps: float = 8.0) -> Animation:
        videos = (self.ground_truth, self.gt_flow, self.generated_flow, self.predicted)
        return Animation(self.id, list(zip(SAMPLE_LABELS, videos)), caption=self.text, fps=fps)


def read_logs(
    logs: str | Path | Sequence[str | Path] | Iterable[dict] | Mapping[str, str | Path],
) -> tuple[dict[str, list[tuple[float, float]]], int]:
    """JSONL logs -> ({stage: [(step, loss), ...]}, number of unreadable lines skipped).

    ``logs`` is a JSONL file, a folder (every ``*.jsonl`` below it; links are not followed), a list of
    files, records already parsed, or ``{stage: file}`` (e.g. :meth:`~cogrobot.rundir.RunDir.training_logs`,
    a run's trainings by task).
    Lines without numeric "step" and "loss" are ignored (other events share the files); a line that
    is not JSON (e.g. cut off by a kill) is counted and skipped. The stage is the "stage" key, else the
    file's stage in a mapping, else "train".
    """
    records: list[tuple[str, dict]] = []
    bad = 0
    if isinstance(logs, (str, Path)):
        logs = [logs]
    items = logs.items() if isinstance(logs, Mapping) else ((None, item) for item in logs)
    for label, item in items:
        if isinstance(item, dict):
            records.append((label, item))
            continue
        path = Path(item)
        files = sorted(path.rglob("*.jsonl")) if path.is_dir() else [path]
        for f in files:
            found, skipped = read_jsonl(f)
            records += [(label, rec) for rec in found]
            bad += skipped
    curves: dict[str, list[tuple[float, float]]] = {}
    for label, rec in records:
        step, loss = rec.get("step"), rec.get("loss")
        if isinstance(step, (int, float)) and isinstance(loss, (int, float)) and not isinstance(loss, bool):
            curves.setdefault(str(rec.get("stage") or label or "train"), []).append((float(step), float(loss)))
    return {k: sorted(v) for k, v in curves.items()}, bad


def curves_caption(curves: dict[str, list[tuple[float, float]]]) -> str:
    """One line naming every plotted stage, its last step and its last loss."""
    parts = [f"{stage} ({pts[-1][0]:.0f} steps, last loss {pts[-1][1]:.4g})" for stage, pts in curves.items()]
    return "One panel per training: " + "; ".join(parts) + "."


def loss_plot_png(curves: dict[str, list[tuple[float, float]]]) -> bytes:
    """One small panel per stage (stages differ in scale), log y when every loss is positive."""
    return _panels_png({stage: ("loss", pts, None) for stage, pts in curves.items()}, log_y=True)


def held_out_plot_png(held_out: Mapping[str, Mapping[str, Any]]) -> bytes:
    """One panel per training: its held-out metric by step, the best step marked (see :func:`write_report`)."""
    panels = {}
    for task, c in held_out.items():
        values = [(r["step"], r.get(c["metric"])) for r in c["rows"]]
        pts = [(float(x), float(y)) for x, y in values if isinstance(y, (int, float)) and not isinstance(y, bool)]
        best = next((p for p in pts if p[0] == c.get("best_step")), None)
        panels[task] = (c["metric"], pts, best)
    return _panels_png(panels, log_y=False, marker="o")


def _panels_png(panels: dict[str, tuple[str, list, tuple | None]], log_y: bool, marker: str | None = None) -> bytes:
    """One small panel per name: (y label, [(x, y)], a point to mark or None); log y (``log_y``) where every y
    is positive."""
    from matplotlib.figure import Figure

    n = len(panels)
    cols = min(n, 3)
    rows = -(-n // cols)
    fig = Figure(figsize=(4 * cols, 2.8 * rows), dpi=90, layout="constrained")
    for i, (name, (ylabel, pts, mark)) in enumerate(panels.items()):
        ax = fig.add_subplot(rows, cols, i + 1)
        if pts:
            xs, ys = zip(*pts)
            ax.plot(xs, ys, lw=1.2, marker=marker, ms=3)
            if log_y and min(ys) > 0:
                ax.set_yscale("log")
        if mark is not None:
            ax.plot(*mark, marker="*", ms=11, color="tab:red", ls="none", label="best")
            ax.legend(fontsize=8)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("step")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def held_out_caption(held_out: Mapping[str, Mapping[str, Any]]) -> str:
    """One sentence per training: how many evaluations, its best score and step."""
    parts = []
    for task, c in held_out.items():
        best = (
            f"best {c['metric']} {c['best']:.4g} at step {c['best_step']}" if c.get("best") is not None else "no best"
        )
        parts.append(f"{task}: {len(c['rows'])} evaluations, {best}")
    return "Held-out scores every train.eval_every steps (the best marked): " + "; ".join(parts) + "."


def _img(data: bytes, mime: str, alt: str, cls: str) -> str:
    b64 = base64.b64encode(data).decode()
    return f'<img class="{cls}" alt="{html.escape(alt)}" src="data:{mime};base64,{b64}">'


def _metrics_html(metrics: dict[str, Any] | None) -> str:
    if not metrics:
        return "<p>No metrics were computed for this run.</p>"
    verdicts = "".join(f"<li>{html.escape(line)}</li>" for line in baseline_sentences(metrics))
    verdicts = f"<ul>{verdicts}</ul>" if verdicts else ""
    head = "<tr><th>Metric</th><th>Mean ± std</th><th>95% CI</th><th>n</th><th>Note</th></tr>"
    body = "".join(
        "<tr"
        + (' class="na"' if r[1] == "unavailable" else "")
        + ">"
        + "".join(f"<td>{html.escape(c)}</td>" for c in r)
        + "</tr>"
        for r in table_rows(metrics)
    )
    info = f"CI: {metrics['ci_method']}. Scored: {metrics['scored_frames']}. Clips: {metrics['n_clips']}."
    note = f'<p class="small">{html.escape(info)}</p>'
    clip_head = "<tr><th>clip</th>" + "".join(f"<th>{k}</th>" for k in PER_CLIP) + "</tr>"
    clip_rows = "".join(
        f"<tr><td>{html.escape(str(c['id']))}</td>"
        + "".join(f"<td>{'—' if c.get(k) is None else f'{c[k]:.4g}'}</td>" for k in PER_CLIP)
        + "</tr>"
        for c in metrics["clips"]
    )
    clips = f"<details><summary>Per clip</summary><table>{clip_head}{clip_rows}</table></details>"
    return f"{verdicts}<table>{head}{body}</table>{note}{clips}"


def _animations_html(anims: Sequence[Animation], empty: str) -> str:
    if not anims:
        return f"<p>{html.escape(empty)}</p>"
    parts = []
    for a in anims:
        labels = " | ".join(label + ("" if video is not None else " (n/a)") for label, video in a.panels)
        gif = gif_bytes(side_by_side([v for _, v in a.panels]), a.fps)
        cap = f'<div class="small">{html.escape(a.caption)}</div>' if a.caption else ""
        parts.append(
            f"<figure><figcaption><b>{html.escape(a.title)}</b>: {html.escape(labels)}{cap}</figcaption>"
            f"{_img(gif, 'image/gif', a.title, 'anim')}</figure>"
        )
    return "".join(parts)


CSS = """
body{font-family:system-ui,sans-serif;margin:2em;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}
tr.na td{color:#888}.small{font-size:85%;color:#555}pre{background:#f5f5f5;padding:1em;overflow:auto}
img.anim{image-rendering:pixelated;width:auto;height:192px}figure{margin:1em 0}
"""


def write_report(
    path: str | Path,
    config_yaml: str,
    logs,
    metrics: dict[str, Any] | None,
    samples: Sequence[Sample],
    rollouts: Sequence[Animation] | None = None,
    title: str | None = None,
    held_out: Mapping[str, Mapping[str, Any]] | None = None,
) -> Path:
    """Write the report page to ``path`` (atomically) and return it.

    ``logs``: see :func:`read_logs` (a run's: ``RunDir.training_logs()``); ``metrics``: the dict from
    :mod:`cogrobot.eval.evaluate` (or None); ``samples``: validation clips; ``rollouts``: policy rollouts
    (e.g. panels "predicted plan", "executed"), or None to leave the section out; ``held_out``: by training,
    its held-out curve (``metric``, ``best``, ``best_step`` and ``rows``, one record of scores per evaluation with
    its ``step``: :func:`cogrobot.train.curves.curve`), a section of its own when any training has one.
    """
    path = Path(path)
    title = title or f"cogrobot run: {path.parent.resolve().name}"
    curves, bad = read_logs(logs)
    if curves:
        loss = _img(loss_plot_png(curves), "image/png", f"loss curves: {', '.join(curves)}", "plot")
        loss += f'<p class="small">{html.escape(curves_caption(curves))}</p>'
        if bad:
            loss += f'<p class="small">{bad} unreadable log lines skipped.</p>'
    else:
        loss = "<p>No loss records (JSON lines with 'step' and 'loss') were found.</p>"
    sections = [("Metrics", _metrics_html(metrics)), ("Loss curves", loss)]
    if held_out:
        plot = _img(held_out_plot_png(held_out), "image/png", f"held-out scores: {', '.join(held_out)}", "plot")
        sections.append(("Held-out scores", plot + f'<p class="small">{html.escape(held_out_caption(held_out))}</p>'))
    sections.append(
        ("Validation samples", _animations_html([s.animation() for s in samples], "No validation samples."))
    )
    if rollouts is not None:
        sections.append(("Policy rollouts", _animations_html(rollouts, "No rollouts.")))
    sections.append(("Config", f"<pre>{html.escape(config_yaml)}</pre>"))
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    body = "".join(f"<section><h2>{name}</h2>{content}</section>" for name, content in sections)
    page = (
        f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
        f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>"
        f'<p class="small">Written {stamp}.</p>{body}</body></html>\n'
    )
    write_text(path, page)
    return path
