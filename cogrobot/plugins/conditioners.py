"""The built-in flow conditioners: ``none`` (SFT baseline), ``concat`` (the paper's) and ``cross-attention``.

Shapes: the generator's noisy latent and the flow latent are both (B, C, F, H, W).
- none:            latent unchanged, no tokens.
- concat:          (B, 2C, F, H, W): flow latent channels appended; no tokens.
- cross-attention: latent unchanged; (B, F * H/p * W/p, context_dim) flow tokens for the context.
"""

from __future__ import annotations

import torch
from pydantic import Field
from torch import nn

from cogrobot.core import ComponentConfig, FlowConditioner
from cogrobot.hookspecs import hookimpl
from cogrobot.nn import patchify, sincos_3d


def _require(flow_latent: torch.Tensor | None, name: str) -> torch.Tensor:
    if flow_latent is None:
        raise ValueError(f"conditioner '{name}' needs a flow latent, got None")
    return flow_latent


class NoConditioner(FlowConditioner):
    """No flow: the generator predicts from first frame and text alone (the SFT baseline)."""

    name = "none"
    uses_flow = False

    class Config(ComponentConfig):
        pass

    @property
    def added_channels(self) -> int:
        return 0

    def condition_input(self, latent, flow_latent=None):
        return latent

    def context_tokens(self, flow_latent=None):
        return None


class ConcatConditioner(FlowConditioner):
    """Concatenate the flow latent to the noisy video latent on the channel axis (the paper, Sec. 3.2)."""

    name = "concat"

    class Config(ComponentConfig):
        pass

    @property
    def added_channels(self) -> int:
        return self.latent_channels

    def condition_input(self, latent, flow_latent):
        flow_latent = _require(flow_latent, self.name)
        if flow_latent.shape != latent.shape:
            raise ValueError(
                f"flow latent {tuple(flow_latent.shape)} must match the video latent {tuple(latent.shape)}"
            )
        return torch.cat([latent, flow_latent], dim=1)

    def context_tokens(self, flow_latent=None):
        return None


class CrossAttentionConditioner(FlowConditioner):
    """Project p x p patches of every flow-latent frame to tokens that join the attention context."""

    name = "cross-attention"

    class Config(ComponentConfig):
        patch_size: int = Field(2, ge=1, description="Spatial patch size p of a flow token, in latent pixels.")

    def __init__(self, config=None, *, latent_channels: int = 4, context_dim: int = 64):
        super().__init__(config, latent_channels=latent_channels, context_dim=context_dim)
        p = self.config.patch_size
        self.proj = nn.Linear(latent_channels * p * p, context_dim)
        self.norm = nn.LayerNorm(context_dim)

    @property
    def added_channels(self) -> int:
        return 0

    def condition_input(self, latent, flow_latent=None):
        return latent

    def context_tokens(self, flow_latent):
        flow_latent = _require(flow_latent, self.name)
        _, _, f, h, w = flow_latent.shape
        p = self.config.patch_size
        tokens = self.proj(patchify(flow_latent, p))  # (B, N, D)
        pos = sincos_3d(f, h // p, w // p, self.context_dim, device=tokens.device).to(tokens.dtype)
        return self.norm(tokens + pos)


@hookimpl
def register_flow_conditioners(register):
    register(NoConditioner)
    register(ConcatConditioner)
    register(CrossAttentionConditioner)
