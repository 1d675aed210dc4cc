"""Closed-loop validation while a policy trains (``cogrobot train policy --val-sim``): the rollouts' success rate
picks the exported weights (higher is better), beside the held-out open-loop error; bad settings fail first."""

from __future__ import annotations

import json

import pytest
import torch
from click.testing import CliRunner

from cogrobot.assembler import Assembler
from cogrobot.cli import main
from cogrobot.core.errors import ConfigError
from cogrobot.data.episodes import write_episode
from cogrobot.data.synthetic import synthetic_episode
from cogrobot.registry import get_registry
from cogrobot.rundir import RunDir


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    """Four synthetic 12-step episodes at 32 px with ALOHA's 14 joints (the rollouts are in ALOHA)."""
    out = tmp_path_factory.mktemp("val-episodes")
    for i in range(4):
        write_episode(out / f"ep{i}.hdf5", synthetic_episode(steps=12, size=32, dim=14, seed=i))
    return out


class Scripted:
    """A stand-in for RolloutValidation that returns the given success rates in turn and records each call."""

    metric = "rollout_success"

    def __init__(self, rates):
        self.rates, self.calls, self.checked = list(rates), [], []

    def check(self, policy):
        self.checked.append(policy.name)

    def __call__(self, policy):
        self.calls.append({k: v.detach().clone() for k, v in policy.state_dict().items()})
        return {self.metric: self.rates[len(self.calls) - 1]}


def test_rollout_success_picks_the_exported_weights_beside_the_open_loop_error(episodes, tmp_path, tiny):
    from cogrobot.policy.train import train_policy
    from cogrobot.rundir import load_policy

    sets = ["policy.val_fraction=0.25", "train.eval_every=1", "train.steps=3", "train.warmup_steps=0"]
    config = tiny.config(*sets, policy="act")
    rollouts = Scripted([0.2, 0.7, 0.5])  # step 2 is the best; a lower-is-better rule would pick step 1
    summary = train_policy(Assembler(config, get_registry()), RunDir(tmp_path / "run"), episodes, rollouts=rollouts)
    assert rollouts.checked == ["act"] and len(rollouts.calls) == 3
    assert summary["validation"]["metric"] == "rollout_success" and summary["validation"]["best_step"] == 2
    curve = [json.loads(x) for x in (tmp_path / "run" / "train" / "policy" / "val.jsonl").read_text().splitlines()]
    assert [r["rollout_success"] for r in curve] == [0.2, 0.7, 0.5]
    assert all("open_loop_mse" in r for r in curve)  # the held-out error is still logged
    exported = load_policy(tmp_path / "run", get_registry()).state_dict()
    assert all(torch.equal(exported[k], v) for k, v in rollouts.calls[1].items())  # step 2's (EMA) weights


def test_train_policy_with_rollouts_in_aloha_then_bad_settings(episodes, tmp_path, tiny):
    run = tmp_path / "run"
    args = ["train", "policy", "--episodes", str(episodes), "--run-dir", str(run), "--steps", "2"]
    val = ["--val-sim", "aloha", "--val-set", "task=transfer-cube", "--val-set", "image_size=32"]
    val += ["--val-rollouts", "2", "--val-max-steps", "3"]
    sets = tiny.args("train.warmup_steps=0", "train.eval_every=2", policy="act")
    result = CliRunner().invoke(main, [*args, *val, *sets])
    assert result.exit_code == 0, result.output
    curve = [json.loads(x) for x in (run / "train" / "policy" / "val.jsonl").read_text().splitlines()]
    assert curve == [{"step": 2, "rollout_success": 0.0}]  # 3 steps cannot solve transfer-cube
    bad = CliRunner().invoke(main, [*args[:-4], "--run-dir", str(tmp_path / "b"), "--val-sim", "gazebo", *sets])
    assert bad.exit_code != 0 and "gazebo" in bad.output and "aloha" in bad.output  # names the valid ones
    assert len(bad.output.strip().splitlines()) == 1
    no_every = tiny.args("train.warmup_steps=0", "train.eval_every=0", policy="act")
    bad = CliRunner().invoke(main, [*args[:-4], "--run-dir", str(tmp_path / "c"), *val, *no_every])
    assert bad.exit_code != 0 and "needs train.eval_every > 0" in bad.output


def test_a_goal_policy_needs_a_planner_for_its_rollouts(episodes, tiny):
    from cogrobot.control.validation import RolloutValidation
    from cogrobot.policy.train import build_policy_training

    config = tiny.config(policy="goal-act")
    rollouts = RolloutValidation(get_registry(), "aloha", {"task": "transfer-cube"}, planner=None)
    with pytest.raises(
        ConfigError, match="policy 'goal-act' is goal-conditioned: give --val-planner RUN or --val-planner oracle"
    ):
        build_policy_training(Assembler(config, get_registry()), episodes, rollouts=rollouts)


def test_a_policy_that_sees_the_predicted_flow_is_refused_oracle_goals_before_training():
    from cogrobot.control.validation import RolloutValidation

    cls = get_registry().get("policy", "goal-diffusion")
    policy = cls(cls.parse_config({"goal_flow": "channels", "goal_cache": "x"}), action_dim=14, state_dim=14)
    with pytest.raises(ConfigError, match="sees the predicted flow .* planner 'oracle' has no text-to-flow model"):
        RolloutValidation(get_registry(), "aloha", {"task": "transfer-cube"}).check(policy)
