"""Closed-loop evaluation: seeds x runs rollouts of a policy (with a planner) in a simulator.

Protocol (the paper's 10 seeds x 10 runs): run r of seed s starts from ``sim.reset(1000 * s + r)``,
so every method meets the same initial states (matched seeds). The success rate of a seed is its
fraction of successful runs; the report gives the mean and standard deviation across seeds and a
95% Wilson interval over all episodes. A rollout that raises (planner, policy, simulator) or
predicts a non-finite action ends as failed with its reason, and the evaluation goes on. A point-cloud
policy (``dp3``) gets each observation's depth and camera from :meth:`Simulator.geometry` (the render that
``cogrobot sim demos --geometry`` records), counted as simulator time; a multi-view policy (``rdt-small``) gets
its ``extra_views`` rendered by the simulator (its ``extra_cameras``, :meth:`EvalSpec.sim_params_for`) and the
task's instruction; other policies render nothing more.

Every episode runs with ``threads`` torch (and OpenCV) threads, one by default: torch's results
depend on its thread count in the last bits, and an episode's outcome must not depend on how it
was scheduled. :func:`cogrobot.control.trained.evaluate_trained` (``cogrobot eval``) runs them
here or in N worker processes (:mod:`cogrobot.control.parallel`), with exactly the same
per-episode results.
"""

from __future__ import annotations

import hashlib
import math
import re
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cogrobot import runtime
from cogrobot.config.evaluation import ClosedLoopConfig
from cogrobot.control.planner import Planner, plans_video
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
    actions_sha1: str = ""  # of the bytes of every action sent to the simulator: equal for equal rollouts
    compile_failed: str | None = None  # why torch.compile had failed in its process by the episode's end (then eager)


@dataclass(frozen=True)
class EvalSpec:
    """What ``cogrobot eval`` evaluates, as plain picklable values: a worker process rebuilds it from these."""

    sim_name: str
    sim_params: dict
    policy_path: str
    planner_spec: str | None = None
    sample_steps: int = 10
    frame_interval: int = 2
    # 'policy' (the policy's own setting), 'off' (receding horizon) or ACT's m: policy.control.controller_for
    temporal_ensemble: float | str = "policy"
    # the DiT's compile mode for every plan of the evaluation (cogrobot.runtime.COMPILE_MODES; see planned_compile)
    compile: str = "auto"
    # a video planner's flow-guided compositing threshold (px) instead of its run's sampling.static_px (None: the run's)
    static_px: float | None = None

    def planned_compile(self, cfg: ClosedLoopConfig, policy) -> str:
        """``on`` or ``off`` for all of the evaluation ``cfg`` of ``policy``: decided once from the most plans it can
        make (:func:`cogrobot.runtime.planned_compile`), so that an episode's actions are a function of its seed
        alone, not of the machine's load, the episodes before it or the workers. No video planner: no plans."""
        plans = cfg.most_plans() if policy.uses_goal and plans_video(self.planner_spec) else 0
        return runtime.planned_compile(plans, None if self.compile == "auto" else self.compile)

    def load_policy(self, registry):
        from cogrobot.rundir import load_policy

        policy = load_policy(self.policy_path, registry)
        self.check_policy(policy)
        return policy

    def check_policy(self, policy, flag: str = "--planner") -> None:
        """A one-line ConfigError when the planner cannot drive ``policy``: a goal-conditioned one without a
        planner, or one that sees the predicted flow with a planner that predicts none. ``flag`` names the
        option that sets the planner."""
        from cogrobot.control.planner import predicts_flow
        from cogrobot.core.errors import ConfigError

        if policy.uses_goal and self.planner_spec in (None, "", "none"):
            raise ConfigError(f"policy '{policy.name}' is goal-conditioned: give {flag} RUN or {flag} oracle")
        if policy.uses_goal_flow and not predicts_flow(self.planner_spec):
            raise ConfigError(
                f"policy '{policy.name}' sees the predicted flow (goal_flow '{policy.config.goal_flow}'), but "
                f"planner '{self.planner_spec}' has no text-to-flow model to predict it (the oracle and SFT runs "
                "have none); give a video run with a trained text-to-flow model"
            )

    def build(self, registry, policy=None) -> tuple[Simulator, Callable[[], object], Planner | None]:
        """(simulator, controller factory, planner or None) through ``registry``, the one way both paths build them.

        ``policy``: the policy :meth:`load_policy` gave, if the caller already holds it. The simulator
        comes last, after the models (any order is safe: the simulators call cogrobot.sim.gl.prepare_gl, which
        loads triton's LLVM before MuJoCo's EGL loads Mesa's llvmpipe).
        """
        from cogrobot.control.planner import load_planner
        from cogrobot.policy.control import controller_for, ensemble_setting

        policy = policy if policy is not None else self.load_policy(registry)
        from cogrobot.core.errors import ConfigError

        plan = None
        if policy.uses_goal:
            plan = load_planner(
                self.planner_spec,
                registry,
                steps=self.sample_steps,
                frame_interval=self.frame_interval,
                static_px=self.static_px,
            )
        sim = registry.build("simulator", self.sim_name, self.sim_params_for(policy, registry))
        if policy.uses_point_cloud and not sim.has_geometry:
            sim.close()
            raise ConfigError(
                f"policy '{policy.name}' sees point clouds, but simulator '{self.sim_name}' renders no depth "
                "(has_geometry is False)"
            )
        m = ensemble_setting(policy, self.temporal_ensemble)  # a bad value fails here, before any episode
        return sim, lambda: controller_for(policy, "off" if m is None else m), plan

    def sim_params_for(self, policy, registry) -> dict:
        """The simulator params, with the policy's ``extra_views`` added to its ``extra_cameras`` (a multi-view
        policy); a one-view policy's are left as they are, so its rollouts render nothing more."""
        views = list(policy.extra_views)
        if not views:
            return self.sim_params
        from cogrobot.core.errors import ConfigError

        if "extra_cameras" not in registry.get("simulator", self.sim_name).Config.model_fields:
            raise ConfigError(
                f"policy '{policy.name}' sees cameras {views} beside the main one, but simulator "
                f"'{self.sim_name}' renders one camera only (its config has no extra_cameras)"
            )
        own = list(self.sim_params.get("extra_cameras") or [])
        return {**self.sim_params, "extra_cameras": own + [v for v in views if v not in own]}

    def planner_label(self, uses_goal: bool) -> str:
        """How eval.json and the default output folder name the planner: none, oracle or the video run's name."""
        if not uses_goal or self.planner_spec in (None, "", "none"):
            return "none"
        return "oracle" if self.planner_spec == "oracle" else Path(self.planner_spec).name


@contextmanager
def torch_threads(n: int):
    """Run the block with ``n`` torch and OpenCV threads, then restore the caller's settings."""
    import cv2
    import torch

    saved = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(n)
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        torch.set_num_threads(saved[0])
        cv2.setNumThreads(saved[1])


def episode_list(cfg: ClosedLoopConfig) -> list[tuple[int, int]]:
    """(seed, run) of every episode, in protocol order (seed-major): the order of ``episodes_detail``."""
    return [(seed, run) for seed in range(cfg.seeds) for run in range(cfg.runs)]


def rollout(
    sim: Simulator,
    controller,
    planner: Planner | None,
    cfg: ClosedLoopConfig,
    seed: int,
    run: int,
    record: bool = False,
) -> Rollout:
    """One episode. ``controller`` is a :class:`cogrobot.policy.control.RecedingHorizon` (or its
    :class:`~cogrobot.policy.control.TemporalEnsemble`), or anything with their ``reset(seed, instruction)``,
    ``needs_plan`` and ``act(obs, goal)``."""
    env_seed = cfg.first_env_seed + 1000 * seed + run
    out = Rollout(seed, run, env_seed)
    digest = hashlib.sha1()
    wants_camera = getattr(controller, "uses_point_cloud", False)  # depth + camera with each observation

    def observed(obs):
        if wants_camera:
            obs.camera = next(iter(sim.geometry().cameras.values()))  # the observation camera's view
        return obs

    try:
        if planner is not None:  # an oracle rolls out the expert here: not part of the per-step timings
            planner.reset(env_seed, sim)
        t0 = time.perf_counter()
        obs = observed(sim.reset(env_seed))
        out.seconds["simulator"] += time.perf_counter() - t0
        controller.reset(env_seed, sim.instruction)  # the instruction is read by a policy that uses it
        wants_flow = getattr(controller, "uses_goal_flow", False)  # the plan's flow frame goes with the goal
        plan, planned_at, goal, goal_flow = None, -cfg.replan_every, None, None
        for step in range(cfg.max_steps):
            if planner is not None:  # every observation, for a planner whose text-to-flow sees earlier frames
                planner.observe(obs.image, step)
            if planner is not None and controller.needs_plan and step - planned_at >= cfg.replan_every:
                plan = planner.plan(obs.image, sim.instruction, step)
                planned_at, goal = step, plan.goal(cfg.goal_frame)
                goal_flow = plan.goal_flow(cfg.goal_frame) if wants_flow else None
                for part, s in plan.seconds.items():
                    out.seconds[part] += s
            if record:
                out.frames.append(obs.image)
                out.plans.append(goal if goal is not None else np.zeros_like(obs.image))
            t0 = time.perf_counter()
            action = controller.act(obs, goal, goal_flow) if wants_flow else controller.act(obs, goal)
            out.seconds["policy"] += time.perf_counter() - t0
            if not np.all(np.isfinite(action)):
                raise FloatingPointError("policy returned a non-finite action")
            digest.update(np.ascontiguousarray(action).tobytes())
            t0 = time.perf_counter()
            obs = observed(sim.step(action))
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
    out.actions_sha1 = digest.hexdigest()
    out.compile_failed = runtime.compile_failure() if runtime.compile_mode() != "off" else None  # off: nothing tried
    return out


def summarize_rollouts(rollouts: list[Rollout], cfg: ClosedLoopConfig) -> dict:
    """Success per seed, mean +- std across seeds, Wilson interval, failure reasons, time per step, and
    ``compile_failed``: why torch.compile failed in the process of an episode (the first in protocol order;
    its plans and the later ones there ran eagerly), None where it never did."""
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
        "compile_failed": next((r.compile_failed for r in rollouts if r.compile_failed), None),
        "episodes_detail": [
            {
                "seed": r.seed,
                "run": r.run,
                "env_seed": r.env_seed,
                "success": r.success,
                "steps": r.steps,
                "reason": r.reason,
                "actions_sha1": r.actions_sha1,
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
    threads: int = 1,
    done: dict[int, Rollout] | None = None,
    journal=None,
    extra: dict | None = None,
) -> dict:
    """``cfg.seeds x cfg.runs`` rollouts in this process, one after another; ``eval.json`` etc. into ``out_dir``.
    ``done``: episodes (by protocol index) a killed evaluation finished, not run again; ``journal``, ``extra``: see
    :func:`collect`."""

    def serial() -> Iterator[tuple[int, Rollout]]:
        with torch_threads(threads):
            controller = make_controller()
            for i, (seed, run) in enumerate(episode_list(cfg)):
                if i not in (done or {}):
                    yield i, rollout(sim, controller, planner, cfg, seed, run, record=i < cfg.animations)

    return collect(serial(), cfg, out_dir, progress, done=done, journal=journal, extra=extra)


def collect(
    results: Iterable[tuple[int, Rollout]],
    cfg: ClosedLoopConfig,
    out_dir: str | Path | None = None,
    progress: bool = True,
    desc: str = "rollouts",
    done: dict[int, Rollout] | None = None,
    journal=None,
    extra: dict | None = None,
) -> dict:
    """Gather ``(episode index, rollout)`` pairs in any order with a progress bar; summarise in protocol order.
    ``done``: episodes finished before (a resumed evaluation's), ``results`` the rest; ``journal``: an
    :class:`~cogrobot.control.journal.EpisodeJournal` each new episode is appended to as it ends; ``extra``: more
    fields for the summary (what was evaluated), in eval.json from its one write."""
    from tqdm import tqdm

    n = cfg.seeds * cfg.runs
    rollouts: list[Rollout | None] = [None] * n
    for i, r in (done or {}).items():
        rollouts[i] = r
    wins = [r.success for r in (done or {}).values()]
    with tqdm(total=n, initial=len(wins), desc=desc, unit="ep", disable=not progress) as bar:
        for i, r in results:
            rollouts[i] = r
            if journal is not None:
                journal.append(r)
            wins.append(r.success)
            bar.update(1)
            bar.set_postfix(success=f"{np.mean(wins):.2f}")
    missing = [i for i, r in enumerate(rollouts) if r is None]
    if missing:
        raise RuntimeError(f"closed-loop evaluation ended without {len(missing)} of its {n} episodes")
    summary = summarize_rollouts(rollouts, cfg) | (extra or {})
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


def first_runs(summary: dict, runs: int, source: str = "eval.json") -> dict:
    """``summary`` (an eval.json) restricted to runs ``0 .. runs - 1`` of every seed, re-summarised: the episodes
    (env seeds) an evaluation with ``--runs runs`` makes, e.g. the paper's 20 trials as the first 2 runs of each seed
    of a 10 x 10. Its actions are that evaluation's too where both ran under one compile mode (``compile``)."""
    from cogrobot.core.errors import ConfigError

    detail = summary.get("episodes_detail") or []
    have = {}
    for e in detail:
        have[int(e["seed"])] = have.get(int(e["seed"]), 0) + 1
    if not have:
        raise ConfigError(f"{source}: no episodes_detail to take runs from")
    if runs < 1 or runs > min(have.values()):
        raise ConfigError(f"{source}: --runs {runs}, but it has {min(have.values())} runs of each seed (1..that)")
    kept = [
        Rollout(
            int(e["seed"]), int(e["run"]), int(e["env_seed"]), bool(e["success"]), int(e["steps"]), e["reason"],
            actions_sha1=e.get("actions_sha1", ""),
        )
        for e in detail
        if int(e["run"]) < runs
    ]  # fmt: skip
    protocol = {k: int(summary[k]) for k in ("max_steps", "replan_every") if summary.get(k)}
    cfg = ClosedLoopConfig(seeds=len(have), runs=runs, **protocol)
    out = {**summary, **summarize_rollouts(kept, cfg)}
    out["seconds_per_step"] = summary.get("seconds_per_step")  # not kept per episode: the whole evaluation's stay
    if "compile_failed" in summary:  # likewise (an eval.json from before it was recorded claims nothing)
        out["compile_failed"] = summary["compile_failed"]
    else:
        out.pop("compile_failed")
    out["animations"] = [a for a in summary.get("animations", []) if (r := _run_of(a)) is not None and r < runs]
    # the compile mode 'cogrobot eval --runs runs' would choose under auto (its own plan count), beside the one used
    plans = cfg.most_plans() if plans_video(summary.get("planner")) and "max_steps" in protocol else 0
    alone = runtime.planned_compile(plans, "auto")
    out["first_runs"] = {"runs": runs, "of": min(have.values()), "compile_alone": alone}
    return out


def _run_of(animation: str) -> int | None:
    """The run of an animation file named as write_outputs names them (rollout_seed{s}_run{r}.gif)."""
    m = re.search(r"_run(\d+)\.", animation)
    return int(m.group(1)) if m else None


__all__ = [
    "ClosedLoopConfig",
    "EvalSpec",
    "Rollout",
    "collect",
    "episode_list",
    "evaluate",
    "first_runs",
    "paired_by_seed",
    "pooled_summary",
    "read_eval_summary",
    "rollout",
    "success_table",
    "summarize_rollouts",
    "wilson_interval",
]


def success_table(summaries: list[dict], labels: list[str] | None = None, baseline: str | None = None) -> str:
    """A markdown table of closed-loop results (the paper's shape): one row per method, one column per task.

    ``summaries`` are ``eval.json`` contents; a row is named by ``labels[i]`` (default: the policy's
    type and its planner). Cells are ``mean ± std`` of the per-seed success rates (in %), the episode
    count and the 95% Wilson interval of the pooled rate; a task a method was not run on is ``-``.
    With ``baseline`` (a row's label), a second table gives each other row's difference to it,
    paired by seed: the mean over seeds of (rate - baseline rate) with a 95% t-interval over seeds.
    Pairing needs matched initial states: both evaluations must have run the same simulator seeds.

    Several evaluations of one row on one task (the same label given twice, e.g. two training seeds) are pooled
    (:func:`pooled_summary`): their seeds become blocks, and a paired difference pairs the i-th evaluation
    with the baseline's i-th on that task, so both need the same number of evaluations there. Default labels
    are made unique instead (``act / none (2)``): a policy type and planner do not say two runs are one method.
    """
    from cogrobot.core.errors import ConfigError

    if not labels:
        labels, seen = [], {}
        for s in summaries:
            name = f"{s.get('policy_type', s.get('policy', '?'))} / {s.get('planner', '?')}"
            seen[name, s.get("task")] = n = seen.get((name, s.get("task")), 0) + 1
            labels.append(name if n == 1 else f"{name} ({n})")
    tasks = list(dict.fromkeys(s.get("task", "?") for s in summaries))
    grouped: dict[str, dict[str, list[dict]]] = {}
    for label, s in zip(labels, summaries):
        grouped.setdefault(label, {}).setdefault(s.get("task", "?"), []).append(s)
    rows = {label: {t: pooled_summary(ss) for t, ss in cells.items()} for label, cells in grouped.items()}
    lines = ["| Method | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    for label, cells in rows.items():
        lines.append(f"| {label} | " + " | ".join(_success_cell(cells[t]) if t in cells else "-" for t in tasks) + " |")
    if baseline is None:
        return "\n".join(lines) + "\n"
    if baseline not in rows:
        raise ConfigError(f"--baseline {baseline!r} is not a row; rows: {', '.join(rows)}")
    lines += [
        "",
        f"Difference to {baseline} in points, paired by seed (mean over seeds [95% t-interval]):",
        "",
        "| Method | " + " | ".join(tasks) + " |",
        "|---|" + "---|" * len(tasks),
    ]
    for label, cells in rows.items():
        if label == baseline:
            continue
        out = []
        for t in tasks:
            base = rows[baseline].get(t)
            out.append("-" if t not in cells or base is None else _paired_cell(cells[t], base))
        lines.append(f"| {label} | " + " | ".join(out) + " |")
    return "\n".join(lines) + "\n"


def pooled_summary(summaries: list[dict]) -> dict:
    """One evaluation (returned as it is), or several of one method on one task pooled into one: every seed of
    each becomes a block (``per_seed`` concatenated in order; the k-th evaluation's seeds renumbered after the
    earlier ones'), successes and episodes summed, mean and std over the blocks, the Wilson interval of the
    pooled rate; ``pooled``: how many. A paired difference then pairs block by block (:func:`paired_by_seed`)."""
    if len(summaries) == 1:
        return summaries[0]
    per_seed, detail, offset = [], [], 0
    for s in summaries:
        per_seed += list(s.get("per_seed") or [])
        detail += [{**e, "seed": int(e["seed"]) + offset} for e in s.get("episodes_detail") or []]
        offset += len(s.get("per_seed") or [])
    wins, n = sum(int(s["successes"]) for s in summaries), sum(int(s["episodes"]) for s in summaries)
    return {
        "task": summaries[0].get("task", "?"),
        "successes": wins,
        "episodes": n,
        "per_seed": per_seed,
        "mean": float(np.mean(per_seed)) if per_seed else 0.0,
        "std": float(np.std(per_seed, ddof=1)) if len(per_seed) > 1 else 0.0,
        "wilson_95": list(wilson_interval(wins, n)),
        "episodes_detail": detail if all(s.get("episodes_detail") for s in summaries) else [],
        "pooled": len(summaries),
        "pooled_seeds": [len(s.get("per_seed") or []) for s in summaries],
    }


def _success_cell(s: dict) -> str:
    lo, hi = s.get("wilson_95") or wilson_interval(s["successes"], s["episodes"])
    counts = f"{s['successes']}/{s['episodes']}; {100 * lo:.0f}-{100 * hi:.0f}"
    pooled = f"; {s['pooled']} evaluations pooled" if s.get("pooled", 1) > 1 else ""
    return f"{100 * s['mean']:.1f} ± {100 * s['std']:.1f} ({counts}{pooled})"


def paired_by_seed(method: dict, base: dict) -> dict:
    """Per-seed success-rate differences ``method - base`` summarised (mean, std, 95% t-interval over seeds).

    Raises ConfigError unless both ran the same simulator seeds per seed group (matched initial states).
    """
    from cogrobot.core.errors import ConfigError
    from cogrobot.eval.stats import summarize

    a, b = method.get("per_seed"), base.get("per_seed")
    if method.get("pooled", 1) != base.get("pooled", 1):
        raise ConfigError(
            f"paired difference pairs pooled evaluations one by one: {method.get('pooled', 1)} evaluations against "
            f"{base.get('pooled', 1)} of the baseline (task {method.get('task')}); give the baseline as many"
        )
    if method.get("pooled_seeds") != base.get("pooled_seeds"):
        raise ConfigError(
            f"paired difference pairs pooled evaluations one by one, but their seeds per evaluation differ: "
            f"{method.get('pooled_seeds')} against the baseline's {base.get('pooled_seeds')} "
            f"(task {method.get('task')})"
        )
    if not a or not b or len(a) != len(b):
        raise ConfigError(
            f"paired difference needs the same number of seeds: {len(a or [])} against {len(b or [])} "
            f"(task {method.get('task')})"
        )
    ea, eb = _env_seeds(method), _env_seeds(base)
    if ea is not None and eb is not None and ea != eb:
        raise ConfigError(
            f"paired difference needs matched initial states, but the two evaluations of task {method.get('task')} "
            "ran different simulator seeds (use the same --seeds, --runs and --first-env-seed)"
        )
    return summarize([x - y for x, y in zip(a, b)])


def _env_seeds(s: dict) -> dict[int, list[int]] | None:
    detail = s.get("episodes_detail")
    if not detail:
        return None
    seeds: dict[int, list[int]] = {}
    for e in detail:
        seeds.setdefault(int(e["seed"]), []).append(int(e["env_seed"]))
    return {k: sorted(v) for k, v in seeds.items()}


def _paired_cell(method: dict, base: dict) -> str:
    d = paired_by_seed(method, base)
    if d["ci_low"] is None:
        return f"{100 * d['mean']:+.1f} (1 seed)"
    return f"{100 * d['mean']:+.1f} [{100 * d['ci_low']:+.1f}, {100 * d['ci_high']:+.1f}]"
