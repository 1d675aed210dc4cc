"""Simulator: bimanual tasks with rendered frames, joint-position actions and a scripted expert."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from cogrobot.core.component import Component


@dataclass
class Observation:
    """What the policy sees after a reset or step."""

    image: np.ndarray  # (H, W, 3) uint8, third-person camera, right way up
    qpos: np.ndarray  # (D,) float32 joint positions + gripper openings, the action layout
    extras: dict[str, Any] = field(default_factory=dict)


class Expert(ABC):
    """A scripted demonstrator for one task; plans in end-effector space, outputs joint actions."""

    @abstractmethod
    def reset(self, sim: Simulator) -> None:
        """Plan for the state the simulator was just reset to."""

    @abstractmethod
    def act(self, obs: Observation) -> np.ndarray | None:
        """(D,) joint-position action, or None once the plan is finished."""


class Simulator(Component, ABC):
    """A task is chosen in the config; ``tasks`` maps each valid task name to its instruction."""

    kind = "simulator"
    _interface = True
    tasks: ClassVar[dict[str, str]] = {}

    def __init__(self, config=None):
        self.config = self.parse_config(config)

    @property
    @abstractmethod
    def instruction(self) -> str:
        """The language instruction of the configured task."""

    @property
    @abstractmethod
    def embodiment(self) -> str:
        """Name of the Embodiment plugin that describes this simulator's robot."""

    @property
    @abstractmethod
    def control_hz(self) -> float:
        """Control steps per simulated second (recorded episodes play back, and teleop retargets, at this rate)."""

    @abstractmethod
    def reset(self, seed: int) -> Observation:
        """Reset to the initial state drawn from ``seed``; the same seed gives the same state."""

    @abstractmethod
    def step(self, action: np.ndarray) -> Observation:
        """Apply one (D,) joint-position action and advance one control step."""

    @abstractmethod
    def success(self) -> bool:
        """Whether the task is solved in the current state."""

    @abstractmethod
    def expert(self) -> Expert:
        """A scripted expert for the configured task."""

    def close(self) -> None:
        """Release renderer and simulator resources."""
