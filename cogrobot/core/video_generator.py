"""VideoGenerator: a conditional latent video diffusion model (text-to-flow, flow-to-video or SFT).

Pixel tensors are (B, F, 3, H, W) float in [-1, 1] with F = 17 frames by default; the first frame
is the observation the prediction starts from. Text arrives as token embeddings (B, L, D) with a
(B, L) bool mask. The generator owns its (frozen) autoencoder and its :class:`FlowConditioner`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch
from torch import nn

from cogrobot.core.component import Component, ComponentConfig
from cogrobot.core.flow_conditioner import FlowConditioner


@dataclass
class VideoBatch:
    """One training batch. ``condition`` is the flow video for flow-to-video, else None.

    ``latents``, when given, holds what the generator's frozen autoencoder makes of the pixels, encoded
    ahead of time (:mod:`cogrobot.train.latents`): ``"video"`` (the target's latent), ``"first_frame"``
    (the first-frame condition) and, for flow-to-video, ``"condition"``. Then the pixel fields may be None.
    """

    first_frame: torch.Tensor | None  # (B, 3, H, W) in [-1, 1]
    video: torch.Tensor | None  # (B, F, 3, H, W) in [-1, 1]: the target (RGB clip or flow video)
    text: torch.Tensor  # (B, L, D)
    text_mask: torch.Tensor  # (B, L) bool
    condition: torch.Tensor | None = None  # (B, F, 3, H, W) in [-1, 1]
    latents: dict[str, torch.Tensor] | None = None


class VideoGenerator(Component, nn.Module, ABC):
    """Train with :meth:`loss`; predict with :meth:`sample`."""

    kind = "generator"
    _interface = True

    def __init__(self, config=None, *, conditioner: FlowConditioner | None = None, text_dim: int = 384):
        nn.Module.__init__(self)
        self.config = self.parse_config(config)
        self.conditioner = conditioner
        self.text_dim = text_dim

    def init_args(self) -> dict:
        return {"conditioner": self.conditioner, "text_dim": self.text_dim}

    @classmethod
    @abstractmethod
    def conditioner_dims(cls, config: ComponentConfig) -> tuple[int, int]:
        """(latent_channels, context_dim) a conditioner for this config must be built with."""

    @property
    @abstractmethod
    def video_shape(self) -> tuple[int, int, int]:
        """(F, H, W): frames and pixel size of the clips this generator is configured for."""

    @property
    def uses_flow(self) -> bool:
        return self.conditioner is not None and self.conditioner.uses_flow

    @abstractmethod
    def loss(self, batch: VideoBatch) -> torch.Tensor:
        """Scalar diffusion training loss (epsilon-prediction on the video latent)."""

    @abstractmethod
    def sample(
        self,
        first_frame: torch.Tensor,
        text: torch.Tensor,
        text_mask: torch.Tensor,
        condition: torch.Tensor | None = None,
        *,
        steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """(B, 3, H, W), (B, L, D), (B, L), optional (B, F, 3, H, W) -> (B, F, 3, H, W) in [-1, 1]."""
