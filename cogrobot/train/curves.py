"""Held-out learning curves: what ``cogrobot train curves`` prints.

A training scored on held-out data (``train.eval_every`` > 0) appends one record per evaluation to its
``val.jsonl`` (:class:`~cogrobot.train.loop.Trainer`); its checkpoints and ``summary.json`` record which metric
picks the best step, the best, and whether the training stopped early. This module reads them back, with the
mean training loss of each evaluation's interval from ``log.jsonl``, for every training under some folders
(a training folder, a run, an ablation's output, ``runs/``), while a training runs or after it ended.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from cogrobot.core.errors import DataError
from cogrobot.io import read_json, read_jsonl
from cogrobot.rundir import TrainDir
from cogrobot.train.state import STEP_RE, latest, training_finished, walk_folders


def _records(path: Path) -> list[dict]:
    """The records with a step of a ``.jsonl`` file; a half-written last line (a training writing it now) is
    skipped."""
    if not path.is_file():
        return []
    return [rec for rec in read_jsonl(path)[0] if isinstance(rec.get("step"), int)]


def curve(train_dir: str | Path) -> dict[str, Any]:
    """One training's held-out curve: ``train_dir``, ``task``, ``metric``, ``best``, ``best_step``, ``status``
    (``finished``, ``stopped`` early, or ``unfinished``: running or killed), ``step`` (the newest checkpoint's,
    or the summary's when finished), ``patience`` and ``rows``: per evaluation its step, every score, and
    ``loss``, the mean training loss logged since the evaluation before (None when nothing was logged), and
    ``export``: which weights are (or will be) its model, ``best`` or ``last`` (``train.export``)."""
    t = TrainDir(train_dir)
    newest = latest(t.checkpoints)
    state = read_json(newest / "state.json") if newest is not None else {}
    finished = training_finished(t)
    summary = read_json(t.summary_file) if finished else {}
    val = summary.get("validation") or state.get("validation") or {}
    config = state.get("config") or {}
    step = summary.get("steps") if finished else int(STEP_RE.match(newest.name).group(1)) if newest else 0
    losses = [(r["step"], r["loss"]) for r in _records(t.log_file) if isinstance(r.get("loss"), (int, float))]
    rows, before = [], -1
    for rec in _records(t.val_file):
        window = [x for s, x in losses if before < s <= rec["step"] and math.isfinite(x)]
        rows.append({**rec, "loss": sum(window) / len(window) if window else None})
        before = rec["step"]
    return {
        "train_dir": str(train_dir),
        "task": summary.get("task") or state.get("task") or Path(train_dir).name,
        "metric": val.get("metric"),
        "best": val.get("best"),
        "best_step": val.get("best_step"),
        "status": "stopped" if val.get("stopped") else "finished" if finished else "unfinished",
        "step": step,
        "patience": config.get("patience"),
        "export": val.get("export") or config.get("export"),
        "rows": rows,
    }


def find_curves(roots: list[str | Path]) -> list[dict[str, Any]]:
    """:func:`curve` of every training with held-out scores under ``roots`` (through links: a run's trainings
    shared with an ablation's cache count), each once, in path order. Raises DataError when there is none."""
    found = [
        curve(_shown(here))
        for here in walk_folders(roots, follow_links=True)
        if here.parent.name == "train" and TrainDir(here).val_file.is_file()
    ]
    if not found:
        raise DataError(
            f"{', '.join(map(str, roots))}: no training with held-out scores (train/<task>/val.jsonl) there; "
            "a training writes them with train.eval_every > 0"
        )
    return found


def _shown(path: Path) -> Path:
    """``path`` relative to the working directory when it lies under it, else as it is."""
    try:
        return path.relative_to(Path.cwd())
    except ValueError:
        return path


def _cell(value) -> str:
    if value is None:
        return ""
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def markdown(c: dict[str, Any]) -> str:
    """A heading line saying where the training stands, then its curve as a table, the best step in bold."""
    best = f"best {c['metric']} {c['best']:.4g} at step {c['best_step']}" if c["best"] is not None else "not scored"
    status = {
        "finished": f"finished at step {c['step']}",
        "stopped": f"stopped early at step {c['step']}: no better {c['metric']} in {c['patience']} evaluations",
        "unfinished": f"unfinished (running, or killed and resumable): newest checkpoint at step {c['step']}",
    }[c["status"]]
    if c["export"] == "last" and c["best"] is not None:
        status += "; its model is the last step's (train.export last), not the best's"
    keys = list(dict.fromkeys(k for r in c["rows"] for k in r if k not in ("step", "loss")))
    lines = [
        f"{c['train_dir']} ({c['task']}): {best}; {status}",
        "",
        "| step | training loss | " + " | ".join(keys) + " |",
        "|" + "---|" * (len(keys) + 2),
    ]
    for r in c["rows"]:
        cells = [_cell(r["step"]), _cell(r["loss"]), *(_cell(r.get(k)) for k in keys)]
        if r["step"] == c["best_step"]:
            cells = [f"**{x}**" if x else x for x in cells]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
