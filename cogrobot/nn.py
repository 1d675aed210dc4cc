"""Neural building blocks shared by generators, conditioners and policies (one copy of each)."""

from __future__ import annotations

import math

import torch
from torch import nn

#: 2 * sqrt(2 / pi): tanh(u) = 2 sigmoid(2u) - 1, so the tanh GELU is x * sigmoid(this * (x + 0.044715 x^3)).
_GELU_TANH_K = 2.0 * math.sqrt(2.0 / math.pi)


def gelu_tanh(x: torch.Tensor) -> torch.Tensor:
    """``F.gelu(x, approximate="tanh")``; under torch.compile written with a sigmoid (the same function).

    Inductor's CPU code for the tanh form costs about 2.5x the sigmoid form (6.3 against 2.7 ms at
    2560 x 1024, one thread); eager aten's own kernel is the faster of the two there.
    """
    if torch.compiler.is_compiling():
        return x * torch.sigmoid(_GELU_TANH_K * (x + 0.044715 * (x * x * x)))
    return nn.functional.gelu(x, approximate="tanh")


def sincos(positions: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """(N,) positions (int or float) -> (N, dim) sinusoidal embedding, [cos | sin] halves."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=positions.device) / half)
    args = positions.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return nn.functional.pad(emb, (0, dim - 2 * half))


def sincos_3d(frames: int, height: int, width: int, dim: int, device=None) -> torch.Tensor:
    """(F * H * W, dim) position embedding of a latent grid, frame-major (F, then H, then W).

    A quarter of the width encodes time and three eighths each encode y and x, as in CogVideoX.
    """
    dt = dim // 4 // 2 * 2
    ds = (dim - dt) // 2 // 2 * 2
    f, y, x = torch.meshgrid(
        torch.arange(frames, device=device),
        torch.arange(height, device=device),
        torch.arange(width, device=device),
        indexing="ij",
    )
    emb = torch.cat([sincos(f.flatten(), dt), sincos(y.flatten(), ds), sincos(x.flatten(), dim - dt - ds)], dim=-1)
    return emb


def patchify(latent: torch.Tensor, p: int) -> torch.Tensor:
    """(B, C, F, H, W) -> (B, F * H/p * W/p, C * p * p) tokens, frame-major."""
    b, c, f, h, w = latent.shape
    if h % p or w % p:
        raise ValueError(f"latent size {h}x{w} is not divisible by patch size {p}")
    x = latent.reshape(b, c, f, h // p, p, w // p, p)
    return x.permute(0, 2, 3, 5, 1, 4, 6).reshape(b, f * (h // p) * (w // p), c * p * p)


def unpatchify(tokens: torch.Tensor, c: int, f: int, h: int, w: int, p: int) -> torch.Tensor:
    """Inverse of :func:`patchify`: (B, F * H/p * W/p, C * p * p) -> (B, C, F, H, W)."""
    b = tokens.shape[0]
    x = tokens.reshape(b, f, h // p, w // p, c, p, p)
    return x.permute(0, 4, 1, 2, 5, 3, 6).reshape(b, c, f, h, w)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish on a (B, C_in, T) sequence -> (B, C_out, T); padding keeps T."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 5, groups: int = 8):
        super().__init__()
        self.conv = nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2)
        self.norm = nn.GroupNorm(groups, out_channels)
        self.act = nn.Mish()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(self.conv(x)))


class FiLMResBlock1d(nn.Module):
    """Residual block of two :class:`Conv1dBlock` with FiLM between them (Perez et al. 2018).

    The condition vector sets a per-channel scale and shift of the first block's output:
    x (B, C_in, T), cond (B, D) -> (B, C_out, T).
    """

    def __init__(self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int = 5, groups: int = 8):
        super().__init__()
        self.block1 = Conv1dBlock(in_channels, out_channels, kernel_size, groups)
        self.block2 = Conv1dBlock(out_channels, out_channels, kernel_size, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_channels))
        self.skip = nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def modulation(self, cond: torch.Tensor, *, activated: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """cond (N, D) -> FiLM (gain, shift), each (N, C_out, 1), with gain = 1 + scale.

        It depends on the condition only: a caller that reuses a condition (the denoising steps of
        one sample) can compute it once, for all of them in one batch, and call :meth:`modulated`.
        ``activated``: ``cond`` is already ``mish(cond)`` (blocks sharing one condition apply it once).
        """
        film = self.film[1](cond) if activated else self.film(cond)
        scale, shift = film.unsqueeze(-1).chunk(2, dim=1)  # (N, C_out, 1) each
        return 1 + scale, shift

    def modulated(self, x: torch.Tensor, gain: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
        """The block with a precomputed :meth:`modulation`: x (B, C_in, T) -> (B, C_out, T)."""
        h = self.block1(x) * gain + shift
        return self.block2(h) + self.skip(x)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.modulated(x, *self.modulation(cond))
