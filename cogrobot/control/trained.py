"""``cogrobot eval``: a trained policy (with its planner) closed loop in a simulator, here or in worker processes."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

from cogrobot import runtime
from cogrobot.config.evaluation import ClosedLoopConfig
from cogrobot.control.closed_loop import EvalSpec, collect, evaluate
from cogrobot.control.journal import EpisodeJournal, identity
from cogrobot.control.parallel import run_episodes, start_server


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
    workers: int = 1,
    threads: int = 1,
    progress: bool = True,
    temporal_ensemble: float | str = "policy",
    static_px: float | None = None,
) -> tuple[dict, Path]:
    """``cogrobot eval``: a trained policy (with its planner) closed loop in simulator ``sim_name``.

    ``planner_spec`` is a video run directory, ``oracle`` or None (see :func:`~cogrobot.control.planner.load_planner`);
    a goal-conditioned policy needs one, others ignore it. Writes ``eval.json``, animations and report.html
    into ``out`` (default: the policy run's ``eval/<sim>-<task>-<planner>``); returns the summary and ``out``.
    ``workers`` > 1 runs the episodes in that many processes (:func:`cogrobot.control.parallel.run_episodes`),
    each with ``threads`` torch threads; the per-episode results are those of ``workers=1``.
    ``temporal_ensemble``: ``"policy"`` (the policy's own setting), ``"off"`` (receding horizon) or ACT's m
    (:func:`cogrobot.policy.control.controller_for`); eval.json records the m used (null: receding horizon), and
    ``compile``, the DiT's compile mode for all of the plans (:meth:`EvalSpec.planned_compile`), with
    ``compile_failed`` (why Inductor failed in this process or a worker, the plans then eager; null: it did not).
    ``static_px``: a video planner's compositing threshold instead of its run's ``sampling.static_px``; eval.json
    records it (null: the run's own).
    """
    from cogrobot.policy.control import ensemble_setting
    from cogrobot.rundir import RunDir

    if workers > 1:
        start_server()  # its imports run while this process loads the policy
    spec = EvalSpec(
        sim_name, dict(sim_params), str(policy_path), planner_spec, sample_steps, frame_interval, temporal_ensemble,
        static_px=static_px,
    )  # fmt: skip
    policy = spec.load_policy(registry)  # fails here, before any worker starts, on a bad path or missing planner
    ensemble = ensemble_setting(policy, temporal_ensemble)  # and on a bad temporal-ensembling value
    spec = replace(spec, compile=spec.planned_compile(cfg, policy))  # one mode for every plan, in every worker
    task = getattr(registry.get("simulator", sim_name).parse_config(sim_params), "task", "default")
    label, kind = spec.planner_label(policy.uses_goal), policy.name
    out = Path(out) if out else RunDir(policy_path).eval_dir(f"{sim_name}-{task}-{label}")
    extra = dict(policy=str(policy_path), planner=label, policy_type=kind, simulator=sim_name, task=task)
    extra.update(workers=workers, replan_every=cfg.replan_every, goal_frame=cfg.goal_frame, max_steps=cfg.max_steps)
    extra.update(temporal_ensemble=ensemble, compile=spec.compile, static_px=static_px)
    journal = EpisodeJournal(out, identity(spec, cfg, threads))
    done = journal.resume(cfg)  # a killed evaluation of the same models and settings goes on where it stopped
    if done and progress:
        print(f"resuming: {len(done)} of {cfg.seeds * cfg.runs} episodes from {journal.path}", file=sys.stderr)
    if workers > 1:
        del policy  # each worker loads its own
        results = run_episodes(spec, cfg, workers, registry, threads=threads, skip=frozenset(done))
        summary = collect(
            results, cfg, out, progress, desc=f"rollouts ({workers} workers)", done=done, journal=journal, extra=extra
        )
    else:
        with runtime.compiling(spec.compile):
            sim, make_controller, plan = spec.build(registry, policy)
            try:
                summary = evaluate(
                    sim, make_controller, plan, cfg, out, progress, threads=threads, done=done, journal=journal,
                    extra=extra,
                )  # fmt: skip
            finally:
                sim.close()
    journal.remove()  # eval.json holds every episode now
    return summary, out


__all__ = ["evaluate_trained"]
