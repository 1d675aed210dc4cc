"""``cogrobot policy goals``: a video run's planner over the training episodes, cached as goals for policy training.

:func:`build_goal_cache` loads the run's planner as ``cogrobot eval`` does (text-to-flow then
flow-to-video, or its SFT generator: :func:`~cogrobot.control.planner.video_planner`) and, for every
episode file, plans from the episode's own frame at steps 0, k, 2k, ... (k = ``every``, the replanning
interval ``cogrobot eval --replan-every`` will use), keeping each plan's predicted clip and flow video
at the generator's size as uint8. A text-to-flow model with a frame history (``data.history_frames``)
is shown the episode's own earlier frames at the steps it reads (:meth:`Planner.history_steps`), as
the closed loop shows it its observations. The folder's layout, and how training picks a goal from it,
are in :mod:`cogrobot.policy.goals` (the policy reads the cache; only this module runs the planner).

- **Deterministic**: plan (episode, step) samples with noise seed :func:`plan_seed` ``(seed, name,
  step)``, and every plan of a cache runs under one compile mode decided from the cache's number of plans
  (:func:`cogrobot.runtime.planned_compile`; the summary records it), so a plan does not depend on which
  plans were made before it in this process, nor on the machine's speed.
- **Resumable**: each episode's plans are written atomically, then its manifest entry; a killed run
  rerun with the same arguments skips the episodes already listed and continues.
- **Keyed**: the manifest's ``planner_key`` digests the planner's model files (config.json +
  model.safetensors of text-to-flow and the video model, XXH3-128), its text encoder spec, frame
  interval and the settings (``every``, DDIM steps, seed, camera); a folder holding another key is
  refused (``force`` starts it over). Each episode entry records the episode file's hash, so a changed
  file is planned again. ``key`` (written when complete) digests the planner key and every episode's
  hash: policies record it in their data.json.

:func:`goal_settings` gives ``cogrobot eval`` the replanning interval and goal frame a policy's goals
were made with (its data.json's ``goals`` record, :func:`trained_goals`).
"""

from __future__ import annotations

import hashlib
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cogrobot import runtime
from cogrobot.core.errors import ConfigError, DataError
from cogrobot.policy import goals as G


def plan_seed(seed: int, name: str, step: int) -> int:
    """The noise seed of the plan made for episode ``name`` at ``step``."""
    return int.from_bytes(hashlib.sha256(f"{seed}:{name}:{step}".encode()).digest()[:8], "little") % (2**63)


def planner_record(run: str | Path, models, planner) -> dict[str, Any]:
    """What identifies a video run's planner: its model files' digests, text encoder, interval, frames, size,
    text-to-flow's DDIM steps and flow-guided compositing."""
    from cogrobot.data.hashing import hash_files
    from cogrobot.rundir import RunDir

    rundir, digests = RunDir(run), {}
    for task, model in (("text-to-flow", models.flow), (models.video_task, models.video)):
        if model is not None:
            folder = rundir.training(task).model
            digests[task] = hash_files([folder / "config.json", folder / "model.safetensors"], "xxh3_128")
    frames, h, w = models.video.video_shape
    record = {
        "run": str(Path(run).resolve()),
        "models": digests,
        "video_task": models.video_task,
        "text_encoder": models.config.text_encoder.model_dump(mode="json") if models.config.text_encoder else None,
        "frame_interval": int(models.config.data.interval),
        "frames": int(frames),
        "size": [int(h), int(w)],
        "flow": bool(planner.predicts_flow),
        "flow_steps": int(getattr(planner, "flow_steps", 0)),
        "static_px": float(getattr(planner, "static_px", 0.0)),
    }
    history = models.flow.history_frames if models.flow is not None else 0
    if history:  # only then: the key of a planner without a history is what it was
        record["history_frames"] = history
    return record


def build_goal_cache(
    registry,
    planner_run: str | Path,
    episodes: str | Path,
    out: str | Path,
    *,
    every: int = 8,
    camera: str | None = None,
    sample_steps: int = 10,
    seed: int = 0,
    device: str = "cpu",
    force: bool = False,
    strict: bool = False,
    log: Callable[[str], None] = print,
    progress: bool = True,
) -> dict[str, Any]:
    """Plan every ``every`` steps of every episode under ``episodes`` with ``planner_run``'s models into ``out``.

    Returns a summary (episodes planned now and before, plans, seconds, the cache key, the bad episode
    files skipped: ``strict`` stops at the first instead).
    """
    from cogrobot.control.planner import video_planner

    planner, models = video_planner(planner_run, registry, steps=sample_steps, device=device)
    return plan_episodes(
        planner,
        planner_record(planner_run, models, planner),
        episodes,
        out,
        every=every,
        camera=camera,
        sample_steps=sample_steps,
        seed=seed,
        force=force,
        strict=strict,
        log=log,
        progress=progress,
    )


def plan_episodes(
    planner,
    record: dict[str, Any],
    episodes: str | Path,
    out: str | Path,
    *,
    every: int = 8,
    camera: str | None = None,
    sample_steps: int = 10,
    seed: int = 0,
    force: bool = False,
    strict: bool = False,
    log: Callable[[str], None] = print,
    progress: bool = True,
) -> dict[str, Any]:
    """The cache of any :class:`~cogrobot.control.planner.Planner` whose ``record`` (:func:`planner_record`'s
    keys: models, frame_interval, frames, flow, ...) identifies it; :func:`build_goal_cache` without the loading."""
    from tqdm import tqdm

    from cogrobot.data.episodes import BadEpisodes, list_episodes, read_frames
    from cogrobot.data.hashing import input_hash, json_digest

    if every < 1:
        raise ConfigError(f"every must be >= 1 control step, got {every}")
    t0, out = time.perf_counter(), Path(out)
    paths = list_episodes(episodes)
    if not paths:
        raise DataError(f"{episodes}: no episode files (*.hdf5, *.h5)")
    names = G.episode_names(paths, episodes)
    settings = {"every": every, "sample_steps": sample_steps, "seed": seed, "camera": camera}
    planner_key = json_digest({"format": G.FORMAT, **{k: v for k, v in record.items() if k != "run"}, **settings})

    manifest = G.read_manifest(out)
    if manifest is not None and (manifest.get("format") != G.FORMAT or manifest.get("planner_key") != planner_key):
        if not force:
            raise ConfigError(
                f"{out}: holds goals of another planner or other settings (planner key "
                f"{str(manifest.get('planner_key'))[:12]} vs {planner_key[:12]}); use another --out or --force"
            )
        shutil.rmtree(out / G.EPISODES, ignore_errors=True)
        manifest = None
    inputs = {n: input_hash(p) for n, p in zip(names, paths)}
    kept = {
        n: e
        for n, e in (manifest or {}).get("episodes", {}).items()
        if n in inputs and e.get("input") == inputs[n] and (out / e["file"]).is_file()
    }
    # one compile mode for the whole cache, from all of its plans, kept in the manifest: a resumed cache plans as
    # an uninterrupted one (a cache begun before the mode was recorded gets today's decision)
    compile_mode = (manifest or {}).get("compile") or runtime.planned_compile(_plans(paths, every))
    asked = runtime.compile_mode()
    if manifest and manifest.get("compile") and asked != "auto" and asked != compile_mode:
        log(f"[goals] {out} was begun with compile {compile_mode}: its remaining plans use it too, not {asked}")
    base = {
        "planner_key": planner_key,
        "planner": record,
        **settings,
        "compile": compile_mode,
        "key": None,
        "complete": False,
    }
    G.write_manifest(out, {**base, "episodes": kept})
    todo = [(n, p) for n, p in zip(names, paths) if n not in kept]
    if kept:
        log(f"[goals] {len(kept)} of {len(names)} episodes already planned in {out}; {len(todo)} to go")
    bad = BadEpisodes(strict)  # as every command that reads episodes: skip and list (strict: stop)
    plans_made, bar = 0, tqdm(total=len(todo), desc="goal cache", unit="ep", disable=not (progress and todo))
    with runtime.compiling(compile_mode):
        try:
            for name, path in todo:
                try:
                    frames, ep = read_frames(path, camera, lambda length: _wanted(planner, length, every))
                except DataError as exc:
                    bad.skip(name, exc)
                    log(f"[goals] skipped {name}: {exc}")
                    bar.update(1)
                    continue
                steps = np.arange(0, len(ep), every)
                at = dict(zip(_wanted(planner, len(ep), every).tolist(), frames))  # step -> frame
                rgb, flow = [], []
                for step in steps.tolist():
                    planner.reset(plan_seed(seed, name, step), None)  # a VideoPlanner reseeds its noise, forgets frames
                    for s in planner.history_steps(step).tolist():  # the episode's own earlier frames, if it sees any
                        planner.observe(at[s], s)
                    plan = planner.plan(at[step], ep.instruction, step)
                    rgb.append(plan.frames)
                    if plan.flow_video is not None:
                        flow.append(plan.flow_video)
                plans = G.EpisodePlans(steps, np.stack(rgb), np.stack(flow) if flow else None)
                rel = G.write_episode(out, name, plans)  # the arrays first, then the entry naming them
                kept[name] = {"file": rel, "input": inputs[name], "steps": int(len(ep)), "plans": int(len(steps))}
                G.write_manifest(out, {**base, "episodes": kept})
                plans_made += len(steps)
                bar.update(1)
        finally:
            bar.close()
    names = [n for n in names if n in kept]
    if not names:
        raise bad.none_usable(episodes)
    key = json_digest({"planner_key": planner_key, "episodes": {n: inputs[n] for n in names}})
    G.write_manifest(out, {**base, "episodes": {n: kept[n] for n in names}, "key": key, "complete": True})
    seconds = time.perf_counter() - t0
    summary = {
        "out": str(out),
        "key": key,
        "episodes": len(names),
        "planned_now": len(todo),
        "reused": len(names) - len(todo),
        "plans_now": plans_made,
        "every": every,
        "frame_interval": record["frame_interval"],
        "frames": record["frames"],
        "flow": record["flow"],
        "compile": compile_mode,
        "seconds": round(seconds, 2),
        "seconds_per_plan": round(seconds / plans_made, 3) if plans_made else None,
        **bad.summary(),
    }
    log(
        f"[goals] {len(names)} episodes ({len(todo)} planned now, {plans_made} plans) every {every} steps "
        f"into {out} in {seconds:.1f} s"
    )
    return summary


def _plans(paths: list[Path], every: int) -> int:
    """How many plans a cache of ``paths`` makes in all (every ``every``-th step of each; unreadable files: none)."""
    from cogrobot.data.episodes import episode_length

    total = 0
    for path in paths:
        try:
            total += -(-episode_length(path) // every)
        except (DataError, OSError):
            continue
    return total


def _wanted(planner, length: int, every: int) -> np.ndarray:
    """Sorted steps of an episode of ``length`` steps that its plans read: every ``every``-th, and their histories."""
    steps = np.arange(0, length, every)
    return np.unique(np.concatenate([steps, *(planner.history_steps(int(s)) for s in steps)]))


def trained_goals(policy_path: str | Path) -> dict[str, Any] | None:
    """The ``goals`` record of the training that made the policy at ``policy_path`` (its data.json), if any.

    ``every`` and ``goal_frame`` there are what ``cogrobot eval`` should replan with to match the goals the
    policy trained on. None for a model folder without its training folder, or a policy trained before
    the record existed.
    """
    from cogrobot.rundir import TrainDir, find_model

    training = TrainDir(find_model(policy_path, "policy").parent)  # a model folder's parent is its training
    if not training.data_file.is_file():
        return None
    goals = training.trained_data().get("goals")
    return goals if isinstance(goals, dict) else None


def goal_settings(
    policy_path: str | Path,
    replan_every: int | None,
    goal_frame: int | None,
    log: Callable[[str], None] = print,
) -> tuple[int, int]:
    """``cogrobot eval``'s (replan_every, goal_frame): those given, else what the policy's goals were made with.

    Defaults: the ``every`` of the goal cache the policy trained on (else 8) and its ``planner_goal_frame``
    (else -1, the last predicted frame). A given value that differs from the training's is kept, with a note.
    """
    record = trained_goals(policy_path) or {}
    trained_every, trained_frame = record.get("every"), record.get("goal_frame")
    if replan_every is None:
        replan_every = trained_every or 8
        if trained_every:
            log(f"replanning every {replan_every} steps, as the policy's goal cache was made")
    elif trained_every and trained_every != replan_every:
        log(f"note: the policy trained on goals planned every {trained_every} steps; replanning every {replan_every}")
    if goal_frame is None:
        goal_frame = -1 if trained_frame is None else trained_frame
    elif trained_frame is not None and trained_frame != goal_frame:
        log(f"note: the policy trained on plan frame {trained_frame} as its goal; the goal is frame {goal_frame}")
    return replan_every, goal_frame


__all__ = ["build_goal_cache", "goal_settings", "plan_episodes", "plan_seed", "planner_record", "trained_goals"]
