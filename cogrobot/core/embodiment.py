"""Embodiment: a dual-arm robot's joints, limits, action layout and kinematics.

Joint vectors are per arm (B, n) float32; poses are (B, 4, 4) homogeneous transforms of the
end effector in the robot base frame, in metres. Grippers are an opening in [0, 1].
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Literal

import numpy as np
import torch

from cogrobot.core.component import Component
from cogrobot.core.types import ActionLayout

Arm = Literal["left", "right"]


class Embodiment(Component, ABC):
    kind = "embodiment"
    _interface = True

    def __init__(self, config=None):
        self.config = self.parse_config(config)

    @property
    @abstractmethod
    def layout(self) -> ActionLayout:
        """The action vector's layout (left arm, left gripper, right arm, right gripper)."""

    @property
    @abstractmethod
    def joint_names(self) -> list[str]:
        """Names of the ``layout.dim`` action entries, in order."""

    @abstractmethod
    def limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper), each (layout.dim,) float32; grippers are [0, 1]."""

    @abstractmethod
    def fk(self, arm: Arm, q: torch.Tensor) -> torch.Tensor:
        """(B, n) joint positions of one arm -> (B, 4, 4) end-effector pose."""

    @abstractmethod
    def ik(self, arm: Arm, target: torch.Tensor, seed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 4, 4) target poses, (B, n) seeds -> (B, n) solutions and (B,) bool converged."""

    def ik_near(
        self, arm: Arm, target: torch.Tensor, seed: torch.Tensor, max_iterations: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`ik` for a caller that uses only a solution near the seed (teleoperation's step limit): solved
        from the seed alone in at most ``max_iterations`` iterations, so an unreachable target costs a bounded
        amount. Default: :meth:`ik` (unbounded); embodiments built on ``cogrobot.kinematics`` bound it."""
        return self.ik(arm, target, seed)

    def clamp(self, action: np.ndarray) -> np.ndarray:
        """Clip (..., layout.dim) commands to the joint and gripper limits."""
        lo, hi = self.limits()
        return np.clip(action, lo, hi).astype(np.float32)
