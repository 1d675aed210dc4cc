"""The flow-aware goal policy (``goal_flow``): its inputs, old checkpoints, and a short closed loop end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cogrobot import checkpoint
from cogrobot.assembler import Assembler
from cogrobot.config import ClosedLoopConfig
from cogrobot.control.closed_loop import EvalSpec, evaluate
from cogrobot.control.goal_cache import plan_episodes
from cogrobot.control.planner import Plan, Planner
from cogrobot.core import ConfigError, Episode, Observation, PolicyBatch
from cogrobot.data.episodes import write_episode
from cogrobot.policy.control import RecedingHorizon
from cogrobot.policy.data import GoalSource
from cogrobot.policy.model import TINY
from cogrobot.registry import get_registry

NEW_FIELDS = ("val_fraction", "goal_flow", "goal_source", "goal_cache", "real_goal_fraction")
NEW_FIELDS += ("planner_goal_frame", "goal_augment")


def build(mode: str, **kw):
    torch.manual_seed(0)
    params = {**TINY, "goal_flow": mode, "goal_cache": None if mode == "none" else "unused", **kw}
    return get_registry().build("policy", "goal-diffusion", params, action_dim=3, state_dim=4)


def batch(flow: bool = True) -> PolicyBatch:
    g = torch.Generator().manual_seed(0)
    s = TINY["image_size"]
    return PolicyBatch(
        torch.rand(2, 2, 3, s, s, generator=g),
        torch.rand(2, 2, 4, generator=g),
        torch.rand(2, TINY["horizon"], 3, generator=g),
        torch.rand(2, 3, s, s, generator=g),
        torch.rand(2, 3, 24, 24, generator=g) if flow else None,  # any size: resized to the policy's
    )


@pytest.mark.parametrize("mode", ["channels", "encoder"])
def test_the_flow_frame_is_an_input(mode):
    policy, b = build(mode), batch()
    assert policy.uses_goal_flow and not build("none").uses_goal_flow
    assert (policy.goal_encoder.net.conv1.in_channels == 6) == (mode == "channels")
    assert (policy.flow_encoder is not None) == (mode == "encoder")
    policy.loss(b).backward()
    assert torch.isfinite(policy.goal_encoder.net.conv1.weight.grad).all()
    policy.eval()
    chunk = policy.predict(b.images, b.state, b.goal, goal_flow=b.goal_flow, generator=torch.Generator().manual_seed(1))
    other = policy.predict(
        b.images, b.state, b.goal, goal_flow=1 - b.goal_flow, generator=torch.Generator().manual_seed(1)
    )
    assert chunk.shape == (2, TINY["horizon"], 3) and not torch.allclose(chunk, other)  # the flow frame matters
    with pytest.raises(ValueError, match="needs goal_flow"):
        policy.predict(b.images, b.state, b.goal)
    with pytest.raises(ConfigError, match="field 'goal_cache'.*needs goal_cache"):
        get_registry().build("policy", "goal-diffusion", {**TINY, "goal_flow": mode})


def test_a_policy_saved_before_the_goal_fields_loads_and_predicts_the_same(tmp_path):
    policy, b = build("none").eval(), batch(flow=False)
    checkpoint.save(policy, tmp_path / "model")
    desc = json.loads((tmp_path / "model" / "config.json").read_text())
    desc["config"] = {k: v for k, v in desc["config"].items() if k not in NEW_FIELDS}  # an older config.json
    (tmp_path / "model" / "config.json").write_text(json.dumps(desc))
    old = checkpoint.load(tmp_path / "model", get_registry()).eval()
    assert not old.uses_goal_flow and GoalSource.of(old) == GoalSource()
    assert old.config.val_fraction == 0 and old.config.goal_source == "real" and old.config.goal_augment == 0
    g = torch.Generator
    torch.testing.assert_close(
        old.predict(b.images, b.state, b.goal, generator=g().manual_seed(2)),
        policy.predict(b.images, b.state, b.goal, generator=g().manual_seed(2)),
    )


# -- a short closed loop ----------------------------------------------------------------------------
class PushSim:
    """qpos[0] must pass 1.0; the 8 x 8 frame's brightness shows it (tests/test_closed_loop.py's LineSim)."""

    instruction = "push"

    def _obs(self):
        return Observation(np.full((8, 8, 3), int(np.clip(self.q[0] * 100, 0, 255)), np.uint8), self.q.copy())

    def reset(self, seed):
        self.q = np.zeros(14, np.float32)
        return self._obs()

    def step(self, action):
        self.q = np.asarray(action, np.float32)
        return self._obs()

    def success(self):
        return bool(self.q[0] > 1.0)


class FlowPlanner(Planner):
    """Plans that hold the current frame 5 times and a flow video whose frame j is filled with 40 j."""

    predicts_flow = True

    def reset(self, seed, sim):
        pass

    def plan(self, frame, instruction, step):
        flow = np.broadcast_to((40 * np.arange(5, dtype=np.uint8))[:, None, None, None], (5, 8, 8, 3)).copy()
        return Plan(np.repeat(frame[None], 5, axis=0), flow)


RECORD = {"models": {"stand-in": "0"}, "frame_interval": 2, "frames": 5, "size": [8, 8], "flow": True}


def test_flow_policy_trains_on_cached_plans_and_gets_the_plans_flow_in_closed_loop(tmp_path, tiny):
    from cogrobot.control.goal_cache import goal_settings
    from cogrobot.policy.train import train_policy
    from cogrobot.rundir import RunDir, load_policy

    rng = np.random.default_rng(0)
    for i in range(2):
        frames = (rng.random((20, 8, 8, 3)) * 255).astype(np.uint8)
        q = np.cumsum(rng.normal(0, 0.05, (20, 14)), axis=0).astype(np.float32)
        write_episode(tmp_path / "eps" / f"ep{i}.hdf5", Episode({"top": frames}, q, np.roll(q, -1, 0), "push"))
    plan_episodes(FlowPlanner(), RECORD, tmp_path / "eps", tmp_path / "goals", every=8, progress=False)
    sets = ["policy.goal_source=planner", f"policy.goal_cache={tmp_path / 'goals'}", "policy.goal_flow=channels"]
    config = tiny.config(*sets, "train.steps=2", policy="goal-diffusion")
    train_policy(Assembler(config, get_registry()), RunDir(tmp_path / "run"), tmp_path / "eps", log=lambda m: None)
    goals = json.loads((tmp_path / "run" / "train" / "policy" / "data.json").read_text())["goals"]
    assert goals["source"] == "planner" and goals["flow"] and goals["every"] == 8 and goals["frame_interval"] == 2
    notes = []  # cogrobot eval replans as the cache was made unless told otherwise, and says so
    assert goal_settings(tmp_path / "run", None, None, log=notes.append) == (8, -1)
    assert goal_settings(tmp_path / "run", 16, 2, log=notes.append) == (16, 2)
    assert "every 8 steps" in notes[0] and "planned every 8 steps; replanning every 16" in notes[1]

    policy = load_policy(tmp_path / "run", get_registry())
    seen = []
    predict = policy.predict

    def spy(images, state, goal=None, **kw):
        seen.append(kw.get("goal_flow"))
        return predict(images, state, goal, **kw)

    policy.predict = spy
    cfg = ClosedLoopConfig(seeds=1, runs=2, max_steps=12, replan_every=8, goal_frame=3, animations=0)
    summary = evaluate(PushSim(), lambda: RecedingHorizon(policy), FlowPlanner(), cfg, None, progress=False)
    assert summary["episodes"] == 2 and set(summary["failures"]) <= {"no success within 12 steps"}, summary
    assert len(seen) == 6 and all(f is not None for f in seen)  # a chunk every 4 steps, each with the flow frame
    assert all(torch.allclose(f, torch.full_like(f, 120 / 255)) for f in seen)  # frame 3 of the plan's flow video

    for planner in ("oracle", str(tmp_path / "sft-run")):  # an SFT run: no text-to-flow model
        with pytest.raises(ConfigError, match="has no text-to-flow model to predict it"):
            EvalSpec("aloha", {}, str(tmp_path / "run"), planner).load_policy(get_registry())
