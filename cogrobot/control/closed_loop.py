"""Closed-loop evaluation: seeds x runs rollouts of a policy (with a planner) in a simulator.

Protocol (the paper's 10 seeds x 10 runs): run r of seed s starts from ``sim.reset(1000 * s + r)``,
so every method meets the same initial states (matched seeds). The success rate of a seed is its
fraction of successful runs; the report gives the mean and standard deviation across seeds and a
95% Wilson interval over all episodes. A rollout that raises (planner, policy, simulator) or
predicts a non-finite action ends as failed with its reason, and the evaluation goes on.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cogrobot.config.evaluation import ClosedLoopConfig
from cogrobot.control.planner import Planner
from cogrobot.core import Simulator
from cogrobot.io import write_json

STAGES = ("flow", "video", "policy", "simulator")


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass
class Rollout:
    seed: int
    run: int
    env_seed: int
    success: bool = False
    steps: int = 0
    reason: str = ""
    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))
    frames: list[np.ndarray] = field(default_factory=list)
    plans: list[np.ndarray] = field(default_factory=list)


def rollout(
    sim: Simulator,
    controller,
    planner: Planner | None,
    cfg: ClosedLoopConfig,
    seed: int,
    run: int,
    record: bool = False,
) -> Rollout:
    """One episode. ``controller`` is a :class:`cogrobot.policy.control.RecedingHorizon`."""
    env_seed = cfg.first_env_seed + 1000 * seed + run
    out = Rollout(seed, run, env_seed)
    try:
        if planner is not None:  # an oracle rolls out the expert here: not part of the per-step timings
            planner.reset(env_seed, sim)
        t0 = time.perf_counter()
        obs = sim.reset(env_seed)
        out.seconds["simulator"] += time.perf_counter() - t0
        controller.reset(env_seed)
        plan, planned_at, goal = None, -cfg.replan_every, None
        for step in range(cfg.max_steps):
            if planner is not None and controller.needs_plan and step - planned_at >= cfg.replan_every:
                plan = planner.plan(obs.image, sim.instruction, step)
                planned_at, goal = step, plan.goal(cfg.goal_frame)
                for part, s in plan.seconds.items():
                    out.seconds[part] += s
            if record:
                out.frames.append(obs.image)
                out.plans.append(goal if goal is not None else np.zeros_like(obs.image))
            t0 = time.perf_counter()
            action = controller.act(obs, goal)
            out.seconds["policy"] += time.perf_counter() - t0
            if not np.all(np.isfinite(action)):
                raise FloatingPointError("policy returned a non-finite action")
            t0 = time.perf_counter()
            obs = sim.step(action)
            out.seconds["simulator"] += time.perf_counter() - t0
            out.steps = step + 1
            if sim.success():
                out.success = True
                break
        else:
            out.reason = f"no success within {cfg.max_steps} steps"
    except Exception as exc:  # a failure of any stage fails this episode only
        out.success = False
        out.reason = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
    return out


def summarize_rollouts(rollouts: list[Rollout], cfg: ClosedLoopConfig) -> dict:
    """Success per seed, mean +- std across seeds, Wilson interval, failure reasons, time per step."""
    per_seed = [float(np.mean([r.success for r in rollouts if r.seed == s])) for s in range(cfg.seeds)]
    wins, n = sum(r.success for r in rollouts), len(rollouts)
    steps = max(1, sum(r.steps for r in rollouts))
    reasons: dict[str, int] = {}
    for r in rollouts:
        if not r.success:
            key = r.reason.split(":")[0] if ":" in r.reason else r.reason
            reasons[key] = reasons.get(key, 0) + 1
    lo, hi = wilson_interval(wins, n)
    return {
        "episodes": n,
        "successes": wins,
        "success_rate": wins / n if n else 0.0,
        "per_seed": per_seed,
        "mean": float(np.mean(per_seed)),
        "std": float(np.std(per_seed, ddof=1)) if len(per_seed) > 1 else 0.0,
        "wilson_95": [lo, hi],
        "failures": reasons,
        "seconds_per_step": {k: sum(r.seconds[k] for r in rollouts) / steps for k in STAGES},
        "episodes_detail": [
            {
                "seed": r.seed,
                "run": r.run,
                "env_seed": r.env_seed,
                "success": r.success,
                "steps": r.steps,
                "reason": r.reason,
            }
            for r in rollouts
        ],
    }


def goal_beside_frame(r: Rollout) -> np.ndarray:
    """(T, H, 2W, 3) uint8: the goal frame the policy was given | the frame it saw."""
    frames = []
    for seen, goal in zip(r.frames, r.plans):
        if goal.shape != seen.shape:
            import cv2

            goal = cv2.resize(goal, (seen.shape[1], seen.shape[0]), interpolation=cv2.INTER_NEAREST)
        frames.append(np.concatenate([goal, seen], axis=1))
    return np.stack(frames)


def evaluate(
    sim: Simulator,
    make_controller: Callable[[], object],
    planner: Planner | None,
    cfg: ClosedLoopConfig,
    out_dir: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Run ``cfg.seeds x cfg.runs`` rollouts; write ``eval.json`` and animations under ``out_dir``."""
    from tqdm import tqdm

    controller = make_controller()
    rollouts = []
    bar = tqdm(total=cfg.seeds * cfg.runs, desc="rollouts", unit="ep", disable=not progress)
    for seed in range(cfg.seeds):
        for run in range(cfg.runs):
            r = rollout(sim, controller, planner, cfg, seed, run, record=len(rollouts) < cfg.animations)
            rollouts.append(r)
            bar.update(1)
            bar.set_postfix(success=f"{np.mean([x.success for x in rollouts]):.2f}")
    bar.close()
    summary = summarize_rollouts(rollouts, cfg)
    if out_dir is not None:
        write_outputs(Path(out_dir), rollouts[: cfg.animations], summary)
    return summary


def write_outputs(out_dir: Path, recorded: list[Rollout], summary: dict) -> None:
    """eval.json, one GIF per recorded rollout (goal | executed) and a report.html showing them."""
    from cogrobot.eval.animate import Animation
    from cogrobot.eval.report import write_report
    from cogrobot.media import write_animation

    out_dir.mkdir(parents=True, exist_ok=True)
    animations, panels = [], []
    for r in recorded:
        if not r.frames:
            continue
        path = write_animation(out_dir / f"rollout_seed{r.seed}_run{r.run}.gif", goal_beside_frame(r), fps=10)
        animations.append(path.name)
        verdict = "success" if r.success else f"failed: {r.reason}"
        panels.append(
            Animation(
                f"seed {r.seed}, run {r.run} ({verdict})",
                [("goal from the plan", np.stack(r.plans)), ("executed", np.stack(r.frames))],
            )
        )
    summary["animations"] = animations
    write_json(out_dir / "eval.json", summary)
    table = {
        k: summary[k] for k in ("episodes", "successes", "mean", "std", "wilson_95", "failures", "seconds_per_step")
    }
    import json

    write_report(
        out_dir / "report.html",
        json.dumps(table, indent=1),
        [],
        None,
        [],
        rollouts=panels,
        title=f"closed-loop evaluation: {out_dir.name}",
    )
    return summary


def evaluate_trained(
    registry,
    sim_name: str,
    sim_params: dict,
    policy_path: str | Path,
    planner_spec: str | None,
    cfg: ClosedLoopConfig,
    out: str | Path | None = None,
    *,
    sample_steps: int = 10,
    frame_interval: int = 2,
) -> tuple[dict, Path]:
    """``cogrobot eval``: a trained policy (with its planner) closed loop in simulator ``sim_name``.

    ``planner_spec`` is a video run directory, ``oracle`` or None (see :func:`~cogrobot.control.planner.load_planner`);
    a goal-conditioned policy needs one, others ignore it. Writes ``eval.json``, animations and report.html
    into ``out`` (default: the policy run's ``eval/<sim>-<task>-<planner>``); returns the summary and ``out``.
    """
    from cogrobot.control.planner import load_planner
    from cogrobot.core.errors import ConfigError
    from cogrobot.policy.control import RecedingHorizon
    from cogrobot.rundir import RunDir, load_policy

    policy = load_policy(policy_path, registry)
    plan = load_planner(planner_spec, registry, steps=sample_steps, frame_interval=frame_interval)
    if policy.uses_goal and plan is None:
        raise ConfigError(f"policy '{policy.name}' is goal-conditioned: give --planner RUN or --planner oracle")
    if not policy.uses_goal:
        plan = None
    sim = registry.build("simulator", sim_name, sim_params)
    try:
        label = "none" if plan is None else ("oracle" if planner_spec == "oracle" else Path(planner_spec).name)
        out = Path(out) if out else RunDir(policy_path).eval_dir(f"{sim_name}-{sim.config.task}-{label}")
        summary = evaluate(sim, lambda: RecedingHorizon(policy), plan, cfg, out)
        summary.update(
            policy=str(policy_path), planner=label, policy_type=policy.name, simulator=sim_name, task=sim.config.task
        )
    finally:
        sim.close()
    write_json(out / "eval.json", summary)
    return summary, out


def read_eval_summary(path: str | Path) -> dict:
    """An ``eval.json`` written by :func:`evaluate_trained` (or the folder holding it)."""
    from cogrobot.core.errors import ConfigError
    from cogrobot.io import read_json

    path = Path(path) / "eval.json" if Path(path).is_dir() else Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no eval.json (run 'cogrobot eval' first)")
    data = read_json(path)
    if "mean" not in data or "task" not in data:
        raise ConfigError(f"{path}: not an eval.json written by 'cogrobot eval' (no 'mean' or 'task')")
    return data


__all__ = [
    "ClosedLoopConfig",
    "Rollout",
    "evaluate",
    "evaluate_trained",
    "read_eval_summary",
    "rollout",
    "success_table",
    "summarize_rollouts",
    "wilson_interval",
]


def success_table(summaries: list[dict], labels: list[str] | None = None) -> str:
    """A markdown table of closed-loop results (the paper's shape): one row per method, one column per task.

    ``summaries`` are ``eval.json`` contents; a row is named by ``labels[i]`` (default: the policy's
    type and its planner). Cells are ``mean ± std`` of the per-seed success rates (in %), with the
    episode count; a task a method was not run on is ``-``.
    """
    labels = labels or [f"{s.get('policy_type', s.get('policy', '?'))} / {s.get('planner', '?')}" for s in summaries]
    tasks = list(dict.fromkeys(s.get("task", "?") for s in summaries))
    rows: dict[str, dict[str, str]] = {}
    for label, s in zip(labels, summaries):
        cell = f"{100 * s['mean']:.1f} ± {100 * s['std']:.1f} ({s['successes']}/{s['episodes']})"
        rows.setdefault(label, {})[s.get("task", "?")] = cell
    lines = ["| Method | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    for label, cells in rows.items():
        lines.append(f"| {label} | " + " | ".join(cells.get(t, "-") for t in tasks) + " |")
    return "\n".join(lines) + "\n"
