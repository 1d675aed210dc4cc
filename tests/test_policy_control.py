"""Receding-horizon control: history padding, replanning every n_action_steps, goals, NaN errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cogrobot.core import Observation
from cogrobot.policy.control import RecedingHorizon
from cogrobot.policy.model import TINY, NonFiniteActionError
from cogrobot.registry import get_registry


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return get_registry().build("policy", "goal-diffusion", TINY, action_dim=3, state_dim=4)


def obs(t: int) -> Observation:
    return Observation(image=np.full((20, 30, 3), t * 10, dtype=np.uint8), qpos=np.full(4, t / 10, dtype=np.float32))


def test_executes_n_action_steps_then_replans(policy):
    ctrl = RecedingHorizon(policy, n_action_steps=3, seed=1)
    goal = np.zeros((40, 40, 3), dtype=np.uint8)
    actions, plans = [], []
    for t in range(7):
        plans.append(ctrl.needs_plan)
        actions.append(ctrl.act(obs(t), goal))
        if t == 0:
            first_chunk = ctrl.last_chunk.copy()
            assert first_chunk.shape == (TINY["horizon"], 3)
    assert plans == [True, False, False, True, False, False, True] and ctrl.predictions == 3
    np.testing.assert_allclose(np.stack(actions[:3]), first_chunk[:3])
    assert len(ctrl.history) == policy.obs_steps and ctrl.history[-1][1][0] == pytest.approx(0.6)


def test_first_observation_fills_the_history_and_seeds_repeat(policy):
    ctrl = RecedingHorizon(policy, seed=5)
    goal = np.full((16, 16, 3), 200, dtype=np.uint8)
    a = ctrl.act(obs(2), goal)
    assert len(ctrl.history) == 2 and np.array_equal(ctrl.history[0][0], ctrl.history[1][0])
    ctrl.reset(seed=5)
    assert ctrl.needs_plan and not ctrl.history
    np.testing.assert_array_equal(ctrl.act(obs(2), goal), a)  # same seed, same observations: same action
    ctrl.reset(seed=6)
    assert not np.allclose(ctrl.act(obs(2), goal), a)


def test_goal_is_required_only_when_planning(policy):
    ctrl = RecedingHorizon(policy, n_action_steps=2)
    with pytest.raises(ValueError, match="needs a goal frame"):
        ctrl.act(obs(0))
    ctrl.reset()
    ctrl.act(obs(0), np.zeros((16, 16, 3), np.uint8))
    ctrl.act(obs(1))  # from the queue: no goal needed
    with pytest.raises(ValueError, match="n_action_steps must be in 1..8"):
        RecedingHorizon(policy, n_action_steps=9)


def test_nan_state_surfaces_as_a_countable_error(policy):
    ctrl = RecedingHorizon(policy)
    bad = obs(0)
    bad.qpos[1] = np.nan
    with pytest.raises(NonFiniteActionError):
        ctrl.act(bad, np.zeros((16, 16, 3), np.uint8))
