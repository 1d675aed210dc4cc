"""Resumable training checkpoints: safetensors for tensors, JSON for everything else; nothing pickled.

A checkpoint is a folder ``<train_dir>/checkpoints/step-XXXXXXXX/`` holding
- ``model.safetensors`` (+ ``config.json`` when the model is a registered component, so
  :func:`cogrobot.checkpoint.load` rebuilds it by name),
- ``optimizer.safetensors``: the optimiser's state dict flattened to tensors (``state.<i>.<key>``),
- ``ema.safetensors``: the EMA weights under the model's own keys (when EMA is on),
- ``state.json``: step, data position, scheduler state, optimiser hyper-parameters (param_groups),
  RNG states (python, numpy, torch CPU/CUDA as base64) and the non-tensor leaves of the flattened dicts.

The folder is written under a temporary name and renamed into place, so a kill mid-write leaves
either the previous checkpoints or a complete new one; :func:`latest` ignores anything unfinished.
"""

from __future__ import annotations

import base64
import json
import os
import random
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cogrobot.core.errors import DataError
from cogrobot.io import read_json, staged_dir
from cogrobot.weights import read_weights, recorded_digest, save_weights

STEP_RE = re.compile(r"^step-(\d{8})$")


# ---------------------------------------------------------------------------------------- flattening
def flatten(obj: Any, prefix: str = "") -> tuple[dict[str, torch.Tensor], Any]:
    """Split a nested dict/list of tensors and JSON values into (tensors by dotted key, JSON skeleton).

    Each tensor is replaced in the skeleton by ``{"__tensor__": key}``; dict keys become strings, and
    ``{"__keys__": [...]}`` remembers int keys (an optimiser's per-parameter state is keyed by index).
    """
    tensors: dict[str, torch.Tensor] = {}

    def walk(x: Any, path: str) -> Any:
        if isinstance(x, torch.Tensor):
            tensors[path] = x.detach().cpu().contiguous().clone()
            return {"__tensor__": path}
        if isinstance(x, dict):
            int_keys = [k for k in x if isinstance(k, int)]
            out = {str(k): walk(v, f"{path}.{k}" if path else str(k)) for k, v in x.items()}
            return {"__dict__": out, "__int_keys__": [str(k) for k in int_keys]} if int_keys else out
        if isinstance(x, (list, tuple)):
            return {
                "__list__": [walk(v, f"{path}.{i}" if path else str(i)) for i, v in enumerate(x)],
                "__tuple__": isinstance(x, tuple),
            }
        if x is None or isinstance(x, (bool, int, float, str)):
            return x
        if isinstance(x, (np.floating, np.integer, np.bool_)):
            return x.item()
        raise TypeError(f"cannot store a {type(x).__name__} at '{path}' in a checkpoint")

    return tensors, walk(obj, prefix)


def unflatten(skeleton: Any, tensors: dict[str, torch.Tensor]) -> Any:
    """Inverse of :func:`flatten`."""
    if isinstance(skeleton, dict):
        if "__tensor__" in skeleton:
            return tensors[skeleton["__tensor__"]]
        if "__list__" in skeleton:
            items = [unflatten(v, tensors) for v in skeleton["__list__"]]
            return tuple(items) if skeleton.get("__tuple__") else items
        if "__dict__" in skeleton:
            ints = set(skeleton["__int_keys__"])
            return {int(k) if k in ints else k: unflatten(v, tensors) for k, v in skeleton["__dict__"].items()}
        return {k: unflatten(v, tensors) for k, v in skeleton.items()}
    return skeleton


# ---------------------------------------------------------------------------------------- RNG states
def _b64(t: torch.Tensor) -> str:
    return base64.b64encode(t.numpy().tobytes()).decode()


def _unb64(s: str) -> torch.Tensor:
    return torch.frombuffer(bytearray(base64.b64decode(s)), dtype=torch.uint8).clone()


def rng_state() -> dict[str, Any]:
    """JSON-able RNG states of python, numpy and torch (CPU and every visible CUDA device)."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {
        "python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
        "numpy": [kind, keys.tolist(), int(pos), int(has_gauss), float(gauss)],
        "torch": _b64(torch.get_rng_state()),
    }
    if torch.cuda.is_available():
        state["cuda"] = [_b64(s.cpu()) for s in torch.cuda.get_rng_state_all()]
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` captured."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, g = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, g))
    torch.set_rng_state(_unb64(state["torch"]))
    if "cuda" in state and torch.cuda.is_available():
        saved = [_unb64(s) for s in state["cuda"]]
        torch.cuda.set_rng_state_all(saved[: torch.cuda.device_count()])


# ---------------------------------------------------------------------------------------- checkpoints
def step_dir(checkpoints: Path, step: int) -> Path:
    return Path(checkpoints) / f"step-{step:08d}"


def list_checkpoints(checkpoints: str | Path) -> list[Path]:
    """Complete checkpoint folders (with state.json), oldest first."""
    root = Path(checkpoints)
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if STEP_RE.match(p.name) and (p / "state.json").is_file()]
    return sorted(found, key=lambda p: int(STEP_RE.match(p.name).group(1)))


def latest(checkpoints: str | Path) -> Path | None:
    found = list_checkpoints(checkpoints)
    return found[-1] if found else None


def save_model_weights(
    model: torch.nn.Module,
    directory: Path,
    name: str = "model.safetensors",
    state: dict[str, torch.Tensor] | None = None,
) -> str:
    """Write ``model``'s (or the given) state dict and return its digest; a registered component
    also gets its config.json, which records the digest of every weights file written beside it."""
    from cogrobot.checkpoint import describe
    from cogrobot.core import Component
    from cogrobot.io import write_json

    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in (state or model.state_dict()).items()}
    digest = save_weights(tensors, directory / name)  # mode as every output (safetensors alone makes 0600)
    if isinstance(model, Component):
        from cogrobot import __version__

        cfg = directory / "config.json"
        weights = read_json(cfg).get("weights", {}) if cfg.exists() else {}
        desc = {"cogrobot_version": __version__, **describe(model), "weights": {**weights, name: digest}}
        write_json(cfg, desc)
    return digest


def write_checkpoint(
    checkpoints: str | Path,
    step: int,
    *,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    ema: dict[str, torch.Tensor] | None,
    meta: dict[str, Any],
    keep_last: int,
) -> Path:
    """Write checkpoint ``step`` atomically (temp folder + rename) and delete all but the newest ``keep_last``."""
    checkpoints = Path(checkpoints)
    checkpoints.mkdir(parents=True, exist_ok=True)
    final = step_dir(checkpoints, step)
    # a checkpoint of the same step, from a run killed after writing it, is replaced
    with staged_dir(final) as tmp:
        digests = {"model.safetensors": save_model_weights(model, tmp)}
        opt_tensors, opt_skeleton = flatten(optimizer.state_dict())
        digests["optimizer.safetensors"] = save_weights(opt_tensors, tmp / "optimizer.safetensors")
        if ema is not None:
            digests["ema.safetensors"] = save_model_weights(model, tmp, "ema.safetensors", state=ema)
        sched_state = {k: v for k, v in scheduler.state_dict().items() if k != "lr_lambdas"}
        state = {"step": step, "optimizer": opt_skeleton, "scheduler": sched_state, "rng": rng_state(), **meta}
        state["digests"] = digests
        (tmp / "state.json").write_text(json.dumps(state, indent=1))
        for f in tmp.iterdir():
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
    for old in list_checkpoints(checkpoints)[:-keep_last]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def read_checkpoint(directory: str | Path, device: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint folder: ``model``/``ema`` state dicts, ``optimizer`` state dict and ``state`` JSON."""
    directory = Path(directory)
    state = read_json(directory / "state.json", missing=f"{directory}: not a training checkpoint (no state.json)")
    digests = state.get("digests") or {}  # absent in checkpoints written before digests existed

    def read(name: str) -> dict[str, torch.Tensor]:
        return read_weights(directory / name, device=str(device), digest=digests.get(name))

    out = {"state": state, "model": read("model.safetensors")}
    out["optimizer"] = unflatten(state["optimizer"], read("optimizer.safetensors"))
    out["ema"] = read("ema.safetensors") if (directory / "ema.safetensors").is_file() else None
    return out


def newest_checkpoint(path: str | Path) -> Path:
    """``path`` itself, or its latest checkpoint when it is a training folder that has one."""
    from cogrobot.rundir import TrainDir

    path = Path(path)
    if TrainDir(path).checkpoints.is_dir():
        return latest(TrainDir(path).checkpoints) or path
    return path


def load_weights_for_init(path: str | Path, prefer_ema: bool = True) -> dict[str, torch.Tensor]:
    """Weights to start a new training from (``--init-from``).

    ``path`` may be a checkpoint folder, a run's training folder (its latest checkpoint is taken),
    or a saved model folder (``model.safetensors``). EMA weights win when present and ``prefer_ema``.
    """
    path = newest_checkpoint(path)
    digests = (read_json(path / "state.json") if (path / "state.json").is_file() else {}).get("digests") or {}
    for name in (["ema.safetensors"] if prefer_ema else []) + ["model.safetensors"]:
        if (path / name).is_file():
            return read_weights(path / name, digest=digests.get(name) or recorded_digest(path, name))
    raise DataError(f"--init-from {path}: no model.safetensors or ema.safetensors there")


def _size(path: Path) -> int:
    """Bytes of the files under ``path`` (links not followed; a file removed meanwhile counts 0)."""
    total = 0
    for folder, _, names in os.walk(path):
        for n in names:
            try:
                total += os.lstat(os.path.join(folder, n)).st_size
            except FileNotFoundError:
                pass
    return total


def walk_folders(roots: list[str | Path], follow_links: bool = False) -> Iterator[Path]:
    """Every folder under ``roots`` (each root included), in path order, each real folder once, not descending into
    ``checkpoints/`` or ``latents/`` folders (nothing of a training's layout lies inside them). ``follow_links``: also
    through linked folders (a run's ``train/<task>`` that links to a shared training; a folder reached by two paths
    is yielded once, under the first), else links are not entered."""
    seen: set[Path] = set()
    for root in roots:
        for folder, dirs, _ in os.walk(os.path.abspath(root), followlinks=follow_links):
            here, real = Path(folder), Path(folder).resolve()
            if real in seen:  # a folder reached again (through a link, or a root given twice)
                dirs[:] = []
                continue
            seen.add(real)
            if here.name in ("checkpoints", "latents"):
                dirs[:] = []
            else:
                dirs[:] = sorted(d for d in dirs if follow_links or not os.path.islink(os.path.join(folder, d)))
            yield here


def training_finished(train_dir) -> bool:
    """Whether the training in ``train_dir`` (a cogrobot.rundir.TrainDir) has finished and is not being extended:
    its weights exported and its summary written at (or past) its newest checkpoint's step, and no checkpoint
    being written. A resumed extension (``--resume --steps N``) is unfinished once it writes a new checkpoint."""
    if not train_dir.summary_file.is_file() or not any(train_dir.model.glob("*.safetensors")):
        return False
    if any(train_dir.checkpoints.glob(".step-*.tmp-*")):
        return False
    newest = latest(train_dir.checkpoints)
    try:
        steps = int(read_json(train_dir.summary_file).get("steps", -1))
    except (ValueError, TypeError, DataError):
        return False
    return newest is None or int(STEP_RE.match(newest.name).group(1)) <= steps


def prune_trainings(
    roots: list[str | Path], keep: int = 1, *, latents: bool = False, dry_run: bool = False
) -> list[dict[str, Any]]:
    """Free the disk that finished trainings under ``roots`` hold beside their result: every checkpoint but the
    newest ``keep`` (a resumed or extended training continues from the newest) and, with ``latents``, the
    latents cached beside an autoencoder or in a run's own ``train/latents`` (encoded again when a training
    next asks for them). A training
    (``<run>/train/<task>``) is finished once it has exported its weights and written its summary; any other
    (running, killed) keeps everything. Linked folders are not followed: a run's link to a shared training is
    pruned where that training lies. ``dry_run``: remove nothing. A finished stage of ``cogrobot run`` stays
    reusable (its record leaves these folders out, cogrobot.experiment.pipeline).

    Returns one record per training found, in path order: ``train_dir``, ``finished``, ``removed`` (the
    folders removed, or that would be) and ``bytes`` (theirs)."""
    from cogrobot.rundir import TrainDir

    if keep < 1:
        raise ValueError(f"keep {keep}: a training keeps at least its newest checkpoint (1 or more)")
    found: list[Path] = []  # each once: walk_folders yields a folder reached twice (a root given twice) once
    caches: list[Path] = []  # a run's own latent cache (<run>/train/latents, no autoencoder of its own)
    for here in walk_folders(roots):
        if here.parent.name == "train" and ((here / "checkpoints").is_dir() or (here / "latents").is_dir()):
            found.append(here)
        elif latents and here.name == "latents" and here.parent.name == "train":
            caches.append(here)
    plans = [(cache, True, [cache]) for cache in sorted(caches)]  # (folder, finished, what goes)
    for root in sorted(found):
        train_dir = TrainDir(root)
        finished = training_finished(train_dir)
        removed = list_checkpoints(train_dir.checkpoints)[:-keep] if finished else []
        if finished and latents and train_dir.latents.is_dir():
            removed.append(train_dir.latents)
        plans.append((root, finished, removed))
    records = []
    for where, finished, removed in plans:
        size = sum(_size(p) for p in removed)
        if not dry_run:
            for p in removed:
                shutil.rmtree(p, ignore_errors=True)  # a trainer may be deleting its own old ones too
        records.append(
            {"train_dir": str(where), "finished": finished, "removed": [str(p) for p in removed], "bytes": size}
        )
    return records


def export_checkpoint(source: str | Path, out: str | Path, registry, ema: bool = True) -> Path:
    """A checkpoint's weights as the model of a new run folder ``out``: ``out/train/<task>/model`` (config.json
    and model.safetensors) with the training folder's data.json and run.yaml beside it, so whatever loads a
    run's model (``cogrobot eval --policy OUT``) uses them. All of ``out/train/<task>`` is written in a temporary
    folder and renamed into place: an interrupted export leaves nothing half-written.

    ``source`` is a checkpoint folder or a training folder (its latest checkpoint). A training that scores
    held-out data exports its best-scoring weights as its model; this gives any other step's, e.g. the last
    (``train.export: last`` does that for new runs). EMA weights when the checkpoint has them and ``ema``.
    """
    from cogrobot import checkpoint as ckpt

    source = newest_checkpoint(source)
    if not (source / "state.json").is_file() or not (source / "config.json").is_file():
        raise DataError(f"{source}: not a training checkpoint (no state.json and config.json)")
    training = source.parent.parent
    if not (training / "data.json").is_file():
        raise DataError(f"{source}: no data.json in {training}: export a checkpoint inside its training folder")
    folder = Path(out) / "train" / training.name
    if folder.exists():
        raise DataError(f"{folder} already exists: export into a new run folder")
    component = ckpt.rebuild(read_json(source / "config.json"), registry)
    component.load_state_dict(load_weights_for_init(source, prefer_ema=ema))
    with staged_dir(folder) as tmp:
        ckpt.save(component, tmp / "model")
        for name in ("data.json", "run.yaml"):
            if (training / name).is_file():
                shutil.copy2(training / name, tmp / name)
    return folder / "model"
