"""GoalPolicy: pi(a_0:n | o_hist, o_goal), an action chunk from an observation history and a goal image.

Images are (B, To, 3, H, W) float in [0, 1] (To = history length), joint state (B, To, Ds),
goal (B, 3, H, W) or None for policies without a goal, actions (B, Ta, Da) in raw units: the
policy normalises internally with statistics given by :meth:`set_normalizer` and saved with it.
A policy whose ``uses_goal_flow`` is True also takes ``goal_flow`` (B, 3, H, W) in [0, 1]: the
planner's predicted flow-video frame at the goal's index (``PolicyBatch.goal_flow`` in training,
the ``goal_flow`` keyword of :meth:`GoalPolicy.predict`); callers pass it only to such policies.
A policy whose ``uses_point_cloud`` is True (``dp3``) sees point clouds instead of images: ``points``
(B, To, N, C) float, N points per step in world metres, C = 3 (xyz) or 6 (xyz + rgb in [0, 1]), made
by :mod:`cogrobot.data.pointcloud` as the policy's ``point_cloud`` (a ``PointCloudSpec``) says;
its ``image_size`` is None and it takes ``images=None``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch
from torch import nn

from cogrobot.core.component import Component


@dataclass
class PolicyBatch:
    images: torch.Tensor | None  # (B, To, 3, H, W) in [0, 1]; None for a policy without images (image_size None)
    state: torch.Tensor  # (B, To, Ds)
    actions: torch.Tensor  # (B, Ta, Da)
    goal: torch.Tensor | None = None  # (B, 3, H, W) in [0, 1]
    goal_flow: torch.Tensor | None = None  # (B, 3, H, W) in [0, 1]: predicted flow-video frame (uses_goal_flow)
    points: torch.Tensor | None = None  # (B, To, N, C) point clouds (uses_point_cloud)


class GoalPolicy(Component, nn.Module, ABC):
    kind = "policy"
    _interface = True

    def __init__(self, config=None, *, action_dim: int = 14, state_dim: int = 14):
        nn.Module.__init__(self)
        self.config = self.parse_config(config)
        self.action_dim = action_dim
        self.state_dim = state_dim

    def init_args(self) -> dict:
        return {"action_dim": self.action_dim, "state_dim": self.state_dim}

    @property
    def uses_goal(self) -> bool:
        return True

    @property
    def uses_goal_flow(self) -> bool:
        """Whether :meth:`predict` also needs the plan's flow-video frame at the goal's index (``goal_flow``)."""
        return False

    @property
    def uses_point_cloud(self) -> bool:
        """Whether :meth:`predict` takes point clouds (``points``, made as the policy's ``point_cloud`` says)."""
        return False

    @property
    @abstractmethod
    def obs_steps(self) -> int:
        """To: how many past frames (and joint states) one prediction looks at."""

    @property
    @abstractmethod
    def action_steps(self) -> int:
        """Ta: length of the predicted action chunk."""

    @property
    @abstractmethod
    def image_size(self) -> int | None:
        """Side of the square images the policy takes (callers resize to it); None: it takes no images."""

    @abstractmethod
    def set_normalizer(self, stats: dict[str, torch.Tensor]) -> None:
        """Per-dimension statistics: ``action_min``/``action_max`` (Da,), ``state_min``/``state_max`` (Ds,)."""

    @abstractmethod
    def loss(self, batch: PolicyBatch) -> torch.Tensor:
        """Scalar training loss."""

    @abstractmethod
    def predict(
        self,
        images: torch.Tensor | None,
        state: torch.Tensor,
        goal: torch.Tensor | None = None,
        *,
        goal_flow: torch.Tensor | None = None,
        points: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """(B, To, 3, H, W) | None, (B, To, Ds), (B, 3, H, W) | None [, goal_flow (B, 3, H, W)]
        [, points (B, To, N, C)] -> (B, Ta, Da) chunk."""

    def reset(self) -> None:
        """Forget any state kept between calls (start of an episode)."""
