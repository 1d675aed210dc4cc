"""The denoiser of the diffusion policies: a 1-D temporal U-Net over an action chunk, FiLM-conditioned.

Shapes: noisy actions x (B, Ta, Da), diffusion step t (B,), condition c (B, Dc) -> (B, Ta, Da).
Time is the convolution axis and action dimensions are channels, as in Diffusion Policy
(Chi et al. 2023). Every residual block is conditioned (FiLM) on [step embedding | c].
With ``len(dims) = L`` the chunk is halved L-1 times, so Ta must be divisible by 2**(L-1).

The FiLM parameters of every block depend on (t, c) only, not on x: :meth:`TemporalUnet1d.modulations`
computes them, :meth:`TemporalUnet1d.denoise` applies the network with them. ``forward`` is the two in a
row; a sampler whose condition is fixed over its denoising steps computes the modulations of all steps
in one batch and calls ``denoise`` per step (``GoalDiffusionPolicy.predict`` does), or
:meth:`TemporalUnet1d.traced_denoise`: the same kernels through a TorchScript trace, without Python
between them (about half the time of a batch-1 step on a CPU, where the ops are small).
"""

from __future__ import annotations

import warnings

import torch
from torch import nn
from torch.nn import functional as F

from cogrobot.nn import Conv1dBlock, FiLMResBlock1d, sincos


class TemporalUnet1d(nn.Module):
    """U-Net with widths ``dims`` (one level each, two FiLM residual blocks a level) and skip connections."""

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        dims: tuple[int, ...] = (64, 128),
        step_dim: int = 64,
        kernel_size: int = 5,
        groups: int = 8,
    ):
        super().__init__()
        self.step_dim = step_dim
        self.step_mlp = nn.Sequential(nn.Linear(step_dim, 4 * step_dim), nn.Mish(), nn.Linear(4 * step_dim, step_dim))
        film_dim = step_dim + cond_dim

        def res(cin: int, cout: int) -> FiLMResBlock1d:
            return FiLMResBlock1d(cin, cout, film_dim, kernel_size, groups)

        widths = [action_dim, *dims]
        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(zip(widths[:-1], widths[1:])):
            last = i == len(dims) - 1
            resample = nn.Identity() if last else nn.Conv1d(cout, cout, 3, stride=2, padding=1)
            self.down.append(nn.ModuleList([res(cin, cout), res(cout, cout), resample]))
        self.mid = nn.ModuleList([res(dims[-1], dims[-1]), res(dims[-1], dims[-1])])
        self.up = nn.ModuleList()
        for cout, cin in reversed(list(zip(dims[:-1], dims[1:]))):  # each level undoes one halving
            upsample = nn.ConvTranspose1d(cout, cout, 4, stride=2, padding=1)
            self.up.append(nn.ModuleList([res(2 * cin, cout), res(cout, cout), upsample]))
        self.head = nn.Sequential(Conv1dBlock(dims[0], dims[0], kernel_size, groups), nn.Conv1d(dims[0], action_dim, 1))
        self._traces: dict = {}  # (device, dtype) -> TorchScript trace of denoise, or None where tracing failed

    def res_blocks(self) -> list[FiLMResBlock1d]:
        """The FiLM residual blocks in the order :meth:`denoise` applies them."""
        down, up = [b for lv in self.down for b in lv[:2]], [b for lv in self.up for b in lv[:2]]
        return down + list(self.mid) + up

    def modulations(self, t: torch.Tensor, cond: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Steps t (N,) and conditions c (N, Dc) -> each res block's FiLM (gain, shift), (N, C, 1) each."""
        film = torch.cat([self.step_mlp(sincos(t.to(cond.device), self.step_dim)), cond], dim=-1)  # (N, Dt + Dc)
        film = F.mish(film)  # every block's FiLM starts with it: once for all
        return [block.modulation(film, activated=True) for block in self.res_blocks()]

    def denoise(self, x: torch.Tensor, mods: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """Noisy actions x (B, Ta, Da) with :meth:`modulations` of B rows -> (B, Ta, Da)."""
        films = iter(mods)
        h = x.transpose(1, 2)  # (B, Da, Ta)
        skips = []
        for block1, block2, downsample in self.down:
            h = block2.modulated(block1.modulated(h, *next(films)), *next(films))
            skips.append(h)
            h = downsample(h)  # (B, C, Ta / 2^level)
        for block in self.mid:
            h = block.modulated(h, *next(films))
        for block1, block2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)  # the skip of the same resolution (the finest one is unused)
            h = upsample(block2.modulated(block1.modulated(h, *next(films)), *next(films)))
        return self.head(h).transpose(1, 2)  # (B, Ta, Da)

    def traced_denoise(self, x: torch.Tensor, mods: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """:meth:`denoise` through a TorchScript trace, made at the first call for this device and dtype.

        The trace runs the same ATen kernels on the same parameters (it holds them, not copies; any batch
        size), without the Python in between. Where ``torch.jit.trace`` is missing or fails, ``denoise``.
        """
        key = (x.device, x.dtype)
        if key not in self._traces:
            self._traces[key] = _trace(_Denoise(self), x, mods)
        traced = self._traces[key]
        return self.denoise(x, mods) if traced is None else traced(x, [t for pair in mods for t in pair])

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        if t.ndim == 0:
            t = t.expand(x.shape[0])
        return self.denoise(x, self.modulations(t.to(x.device), cond))


class _Denoise(nn.Module):
    """What the trace records: ``denoise`` with the modulations as a flat list (gain, shift, gain, ...)."""

    def __init__(self, unet: TemporalUnet1d):
        super().__init__()
        self.unet = unet

    def forward(self, x: torch.Tensor, flat: list[torch.Tensor]) -> torch.Tensor:
        return self.unet.denoise(x, list(zip(flat[0::2], flat[1::2])))


def _trace(module: nn.Module, x: torch.Tensor, mods: list[tuple[torch.Tensor, torch.Tensor]]):
    try:
        with warnings.catch_warnings():  # torch.jit is deprecated in favour of torch.compile, which costs a minute here
            warnings.simplefilter("ignore")
            return torch.jit.trace(module, (x, [t for pair in mods for t in pair]), check_trace=False)
    except Exception:  # noqa: BLE001 - no TorchScript in this torch, or an op it cannot record: stay eager
        return None
