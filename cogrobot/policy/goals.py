"""The goal cache: a planner's predictions on the training episodes, and how training picks goals from them.

``cogrobot policy goals`` (:mod:`cogrobot.control.goal_cache`) runs a video run's planner over every
episode every ``every`` steps and writes a folder; policy training reads it through this module (the
policy never runs the planner). Layout::

    <cache>/goals.json              manifest: format, key, planner (run, model digests, frame interval,
                                    frames, size, flow), every, sample_steps, seed, camera,
                                    episodes {name: {file, input, steps, plans}}, complete
    <cache>/episodes/<name>.npz     steps (P,) int64   control step each plan was made at (0, k, 2k, ...)
                                    frames (P, F, h, w, 3) uint8   the predicted RGB clip of each plan
                                    flow (P, F, h, w, 3) uint8     its predicted flow video (planners with one)

``<name>`` is the episode file's path below the episodes folder without its suffix (as ``cogrobot data
prepare`` names episodes); ``input`` is that file's XXH3-128 (:func:`cogrobot.data.hashing.input_hash`),
so a cache made from other episode files is refused. Frame j of a plan made at step p shows step
``p + j * frame_interval``. Every file is written atomically, the episode's arrays before the manifest
entry that names them, so a killed build leaves only complete episodes listed and a rerun continues.

Picking a goal (:func:`pick`): for a sample at step t with goal step ``target = min(t + n, T - 1)``,
the latest plan made at or before t, and its frame closest to ``target`` (ties to the later frame),
or a fixed frame index (the ``--goal-frame`` a deployment uses).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cogrobot.core.errors import DataError
from cogrobot.io import atomic_path, read_json, write_json

FORMAT = 1
MANIFEST = "goals.json"
EPISODES = "episodes"  # the folder of the per-episode plans


def episode_names(paths, root: str | os.PathLike | None) -> list[str]:
    """Names of episode files: the path below ``root`` (a folder) without suffix, else the file's stem."""
    base = Path(root) if root is not None and Path(root).is_dir() else None
    names = [Path(p).relative_to(base).with_suffix("").as_posix() if base else Path(p).stem for p in paths]
    if len(set(names)) != len(names):
        raise DataError(f"{root}: two episode files share a name; give them distinct names")
    return names


@dataclass
class EpisodePlans:
    """The plans of one episode: ``steps`` (P,), ``frames`` (P, F, h, w, 3) uint8, ``flow`` same or None."""

    steps: np.ndarray
    frames: np.ndarray
    flow: np.ndarray | None = None


def pick(
    steps: np.ndarray, t: int, target: int, interval: int, frames: int, fixed: int | None = None
) -> tuple[int, int]:
    """(plan index, frame index) of the goal for step ``t`` aiming at step ``target``.

    The latest plan made at or before ``t``; its frame ``fixed`` when given (negative from the end),
    else the frame whose step ``p + j * interval`` lies closest to ``target``, clamped to 0..frames-1.
    """
    i = int(np.searchsorted(steps, t, side="right")) - 1
    if i < 0:
        raise DataError(f"the goal cache has no plan at or before step {t} (plans at {steps[:3].tolist()}...)")
    if fixed is not None:
        if not -frames <= fixed < frames:
            raise DataError(f"goal frame {fixed} is outside the cache's {frames}-frame plans")
        return i, fixed % frames
    j = int(np.floor((target - int(steps[i])) / interval + 0.5))
    return i, min(max(j, 0), frames - 1)


class GoalCache:
    """A goal cache folder, read-only: its manifest and each episode's plans (loaded on request)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.manifest = read_json(
            self.root / MANIFEST, missing=f"{self.root}: no goal cache here (make one with 'cogrobot policy goals')"
        )
        if self.manifest.get("format") != FORMAT:
            raise DataError(f"{self.root}: goal cache format {self.manifest.get('format')}, this code reads {FORMAT}")

    key = property(lambda self: self.manifest["key"], doc="Digest of the planner's models, settings and episodes.")
    every = property(lambda self: int(self.manifest["every"]), doc="Control steps between two plans.")
    frame_interval = property(lambda self: int(self.manifest["planner"]["frame_interval"]))
    frames = property(lambda self: int(self.manifest["planner"]["frames"]), doc="F, frames per plan.")
    has_flow = property(lambda self: bool(self.manifest["planner"]["flow"]), doc="Whether plans hold flow videos.")
    complete = property(lambda self: bool(self.manifest.get("complete")))

    def check(self, names: list[str], paths: list, *, flow: bool = False, camera: str | None = None) -> None:
        """Refuse a cache that is unfinished, lacks one of the episodes, was made from other files or another
        ``camera`` (None: each file's first), or has no flow when ``flow``; each error says what to run."""
        from cogrobot.data.episodes import episode_cameras
        from cogrobot.data.hashing import input_hash

        fix = f"build it with 'cogrobot policy goals ... --out {self.root}'"
        episodes = self.manifest.get("episodes", {})
        missing = [n for n in names if n not in episodes]
        if missing:
            raise DataError(f"{self.root}: the goal cache has no plans for episode(s) {missing[:3]}; {fix}")
        if not self.complete:
            raise DataError(f"{self.root}: the goal cache is unfinished; {fix} (it continues where it stopped)")
        if flow and not self.has_flow:
            raise DataError(
                f"{self.root}: the goal cache holds no flow videos (its planner has no text-to-flow model); "
                "a policy with goal_flow needs a planner that predicts flow"
            )
        made, first = self.manifest.get("camera"), (episode_cameras(paths[0]) or [None])[0] if paths else None
        if (made or first) != (camera or first):
            raise DataError(
                f"{self.root}: the goal cache was planned from camera '{made or first}', the policy trains on "
                f"'{camera or first}'; rebuild it with 'cogrobot policy goals ... --camera {camera or first}'"
            )
        for name, path in zip(names, paths):
            if input_hash(path) != episodes[name]["input"]:
                raise DataError(f"{self.root}: episode '{name}' ({path}) differs from the file the cache was made from")

    def episode(self, name: str, *, flow: bool = False) -> EpisodePlans:
        """The plans of episode ``name`` (``flow``: with the flow videos)."""
        entry = self.manifest.get("episodes", {}).get(name)
        if entry is None:
            raise DataError(f"{self.root}: no plans for episode '{name}'")
        with np.load(self.root / entry["file"]) as data:
            return EpisodePlans(data["steps"], data["frames"], data["flow"] if flow and "flow" in data else None)


# ---------------------------------------------------------------------- writing (the builder in cogrobot.control)
def episode_file(name: str) -> str:
    """Where an episode's plans live, relative to the cache folder."""
    return f"{EPISODES}/{name}.npz"


def write_episode(root: Path, name: str, plans: EpisodePlans) -> str:
    """Write one episode's plans atomically; returns the file's path relative to ``root``."""
    rel = episode_file(name)
    arrays = {"steps": np.asarray(plans.steps, np.int64), "frames": np.asarray(plans.frames, np.uint8)}
    if plans.flow is not None:
        arrays["flow"] = np.asarray(plans.flow, np.uint8)
    with atomic_path(root / rel) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)
    return rel


def write_manifest(root: Path, manifest: dict) -> None:
    write_json(root / MANIFEST, {"format": FORMAT, **manifest})


def read_manifest(root: Path) -> dict | None:
    """The manifest of a cache folder, None when there is none yet."""
    return read_json(root / MANIFEST) if (root / MANIFEST).is_file() else None
