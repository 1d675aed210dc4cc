"""A plugin module for the parallel closed-loop tests: a cheap simulator that can crash its process, a tiny policy.

Worker processes load plugins by module name (``Registry(builtins=(..., "closed_loop_plugins"))``),
so these live in an importable module rather than inside a test file. ``push-line``: the action's
first joint moves the state, success once it passes 1.0; ``crash_on`` env seeds end the process in
``reset`` (only ever used in worker processes); ``expect_compile`` fails episodes run under another DiT
compile mode; ``compile_fails`` records a failed torch.compile in the process at each reset, as the DiT does.
``push-forward``: pushes qpos[0] up by 0.15 a step.
"""

from __future__ import annotations

import os

import numpy as np
import torch
from pydantic import Field

from cogrobot import runtime
from cogrobot.core import ComponentConfig, GoalPolicy, Observation, Simulator
from cogrobot.core.errors import ConfigError
from cogrobot.hookspecs import hookimpl


class PushLine(Simulator):
    """qpos[0] starts at (seed % 7) / 10 and must pass 1.0; the frame's brightness shows it."""

    name = "push-line"
    tasks = {"push": "push the line"}

    class Config(ComponentConfig):
        task: str = Field("push", description="The one task.")
        crash_on: list[int] = Field([], description="Env seeds whose reset ends the process (exit code 3).")
        fail_init: bool = Field(False, description="Raise a ConfigError when built.")
        expect_compile: str | None = Field(
            None, description="Fail each episode (at reset) unless COGROBOT_COMPILE is this there (on / off)."
        )
        compile_fails: bool = Field(False, description="At reset, record a failed torch.compile in this process.")

    def __init__(self, config=None):
        super().__init__(config)
        if self.config.fail_init:
            raise ConfigError("push-line: asked to fail (fail_init)")
        self.q = np.zeros(14, np.float32)

    instruction = "push the line"
    embodiment = "none"
    control_hz = 10.0

    def _obs(self) -> Observation:
        return Observation(np.full((8, 8, 3), int(np.clip(self.q[0] * 100, 0, 255)), np.uint8), self.q.copy())

    def reset(self, seed: int) -> Observation:
        if seed in self.config.crash_on:
            os._exit(3)
        seen = os.environ.get("COGROBOT_COMPILE")
        if self.config.expect_compile is not None and seen != self.config.expect_compile:
            raise RuntimeError(f"COGROBOT_COMPILE is {seen!r} in this episode, not {self.config.expect_compile!r}")
        if self.config.compile_fails:
            runtime.note_compile_failure(f"RuntimeError: no compiler (process {os.getpid()})")
        self.q = np.zeros(14, np.float32)
        self.q[0] = (seed % 7) / 10
        return self._obs()

    def step(self, action) -> Observation:
        self.q = np.asarray(action, np.float32)
        return self._obs()

    def success(self) -> bool:
        return bool(self.q[0] > 1.0)

    def expert(self):
        raise ConfigError("push-line has no expert")


class PushForward(GoalPolicy):
    """Action = state with qpos[0] raised by ``gain`` times the step; no goal."""

    name = "push-forward"

    class Config(ComponentConfig):
        gain: float = Field(0.15, description="Push per step.")

    def __init__(self, config=None, *, action_dim: int = 14, state_dim: int = 14):
        super().__init__(config, action_dim=action_dim, state_dim=state_dim)
        self.gain = torch.nn.Parameter(torch.tensor(float(self.config.gain)))

    @property
    def uses_goal(self) -> bool:
        return False

    obs_steps, action_steps, image_size = 1, 2, 8

    def set_normalizer(self, stats) -> None:
        pass

    def loss(self, batch):
        return self.gain * 0

    def predict(self, images, state, goal=None, *, generator=None):
        last = state[:, -1:].repeat(1, self.action_steps, 1).clone()
        last[..., 0] += self.gain.detach() * torch.arange(1, self.action_steps + 1)
        return last


@hookimpl
def register_simulators(register):
    register(PushLine)


@hookimpl
def register_goal_policies(register):
    register(PushForward)
