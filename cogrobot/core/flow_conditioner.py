"""FlowConditioner: how a flow latent enters a video generator.

The generator asks its conditioner two things at every denoising step:
- :meth:`condition_input` may add channels to (or modulate) the noisy latent before patch embedding
  (``concat``, the paper's choice, adds ``latent_channels`` channels);
- :meth:`context_tokens` may return tokens that join the text tokens in the attention context
  (``cross-attention``).
``none`` does neither: the SFT baseline, and the text-to-flow model, which has no flow to condition on.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import torch
from torch import nn

from cogrobot.core.component import Component


class FlowConditioner(Component, nn.Module, ABC):
    """Latents are (B, C, F, H, W): C = ``latent_channels``, F latent frames; tokens are (B, N, context_dim)."""

    kind = "conditioner"
    _interface = True
    #: False for ``none``: the generator then never computes a flow latent. A class attribute, so a run
    #: knows whether it trains text-to-flow and flow-to-video (or the SFT baseline) without building one.
    uses_flow: ClassVar[bool] = True

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        if not isinstance(cls.uses_flow, bool):
            raise TypeError(f"{cls.__module__}.{cls.__qualname__}: 'uses_flow' must be a class attribute True/False")

    def __init__(self, config=None, *, latent_channels: int = 4, context_dim: int = 64):
        nn.Module.__init__(self)
        self.config = self.parse_config(config)
        self.latent_channels = latent_channels
        self.context_dim = context_dim

    def init_args(self) -> dict:
        return {"latent_channels": self.latent_channels, "context_dim": self.context_dim}

    @property
    @abstractmethod
    def added_channels(self) -> int:
        """How many channels :meth:`condition_input` adds to the latent (0 if it only modulates)."""

    @abstractmethod
    def condition_input(self, latent: torch.Tensor, flow_latent: torch.Tensor | None) -> torch.Tensor:
        """(B, C, F, H, W) noisy latent, (B, C, F, H, W) flow latent -> (B, C + added_channels, F, H, W)."""

    @abstractmethod
    def context_tokens(self, flow_latent: torch.Tensor | None) -> torch.Tensor | None:
        """(B, C, F, H, W) flow latent -> (B, N, context_dim) tokens for the attention context, or None."""
