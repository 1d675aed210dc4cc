"""Closed-loop validation of a policy while it trains: ``cogrobot train policy --val-sim ...``.

A held-out open-loop action error need not track closed-loop success (ACT on transfer-cube: 2/20 with its
best-scoring weights, 15/20 with its last; docs/results.md, session 10). With a simulator the Trainer can score
what matters instead: every ``train.eval_every`` steps the policy (its EMA weights) runs ``episodes`` rollouts,
and their success rate (``rollout_success``) picks the exported weights and drives ``train.patience``.

The rollouts reset the simulator from :data:`VALIDATION_ENV_SEED` on (episode i: that + i), a block apart
from the seeds demonstrations are made with (from 0) and from ``cogrobot eval``'s (100000 + 1000 s + r), so
the weights are never chosen on the episodes that later measure them.
"""

from __future__ import annotations

from cogrobot import runtime
from cogrobot.config.evaluation import ClosedLoopConfig
from cogrobot.control.closed_loop import EvalSpec, evaluate

#: Simulator seed of validation rollout 0 (rollout i: + i), apart from demo seeds and ``cogrobot eval``'s.
VALIDATION_ENV_SEED = 200_000


class RolloutValidation:
    """``validation(policy) -> {'rollout_success': rate}``: ``episodes`` closed-loop rollouts of the policy as it
    is now, in simulator ``sim_name`` (``sim_params``: its config, e.g. ``{'task': 'transfer-cube'}``), built
    afresh each call. A goal-conditioned policy gets its goals from ``planner`` (``oracle``: the expert's future
    frames, the cheap choice; or a video run); other policies ignore it. An unknown simulator or a bad field
    fails at construction, a policy the rollouts cannot drive at :meth:`check`: both before any training step."""

    metric = "rollout_success"

    def __init__(
        self,
        registry,
        sim_name: str,
        sim_params: dict,
        *,
        episodes: int = 10,
        max_steps: int = 200,
        planner: str | None = "oracle",
        replan_every: int = 8,
        sample_steps: int = 10,
        frame_interval: int = 2,
    ):
        registry.get("simulator", sim_name).parse_config(sim_params)  # one-line errors naming the valid choices
        self.registry = registry
        self.cfg = ClosedLoopConfig(
            seeds=1,
            runs=episodes,
            max_steps=max_steps,
            replan_every=replan_every,
            animations=0,
            first_env_seed=VALIDATION_ENV_SEED,
        )
        self.spec = EvalSpec(sim_name, dict(sim_params), "", planner, sample_steps, frame_interval)

    def check(self, policy) -> None:
        """Refuse, now, a policy the planner cannot drive (``cogrobot eval``'s checks)."""
        self.spec.check_policy(policy, flag="--val-planner")

    def __call__(self, policy) -> dict[str, float]:
        with runtime.compiling(self.spec.planned_compile(self.cfg, policy)):  # as cogrobot eval: one mode for all
            sim, make_controller, plan = self.spec.build(self.registry, policy)
            try:
                summary = evaluate(sim, make_controller, plan, self.cfg, out_dir=None, progress=False)
            finally:
                sim.close()
        return {self.metric: float(summary["success_rate"])}


__all__ = ["VALIDATION_ENV_SEED", "RolloutValidation"]
