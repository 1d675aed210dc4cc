"""A small causal video autoencoder for ``dit-small`` (the role CogVideoX's 3D VAE plays for CogVideoX).

Compression is spatial (4x or 8x) and temporal (4x, causal): 17 frames -> 5 latent frames, where
latent frame 0 encodes pixel frame 0 alone and latent frame k > 0 encodes frames 4k-3 .. 4k. Every
temporal operation only looks back (frames before 0 are copies of frame 0) and normalisation is per
frame, so a latent frame never depends on later pixel frames. That is what lets the generators give
the first frame the CogVideoX-Fun InP way: the latent of [frame0, blank, blank, ...] has the exact
latent of frame 0 in its first latent frame.

It is a KL-regularised autoencoder (Kingma & Welling; as CogVideoX's VAE): :meth:`loss` is an
L1 + MSE reconstruction term plus a small KL term. It is trained once per dataset (on RGB clips and
flow videos alike) by ``cogrobot train autoencoder`` and frozen afterwards. While training it keeps a
running estimate of the latent standard deviation, so :meth:`encode` returns roughly unit-variance
latents for the diffusion model (the role of ``scaling_factor`` in diffusers' VAEs).

Built for reconstruction per CPU-second (format 2; format 1 was full 3x3x3 causal convolutions
with a level at full resolution: 3.4x-4.3x slower to train per sample and lower validation PSNR at
equal steps, measured by benchmarks/bench_autoencoder.py, figures in docs/models.md):

- no layer at full resolution: the frame enters space-to-depth (2x2 pixels -> 12 channels) and
  leaves depth-to-space, the head initialised to predict each 2x2 block flat (ICNR);
- factorised convolutions: 3x3 spatial convolutions per frame, plus one causal 3-tap temporal
  convolution (1x1 in space) per residual block;
- learned temporal resampling: 2x down stacks frame pairs on the channels (initialised to their
  mean), 2x up splits every frame's channels into two frames (initialised to a repeat);
- parameter-free shortcuts around every spatial down- and upsampling (space-to-channel averages,
  nearest-neighbour copies, as DC-AE's), so the network starts close to a smooth identity;
- channels-last throughout: the tensors are (B, F, H, W, C), every spatial op sees a channels-last
  (B*F, C, H, W) view (oneDNN's fast layout) and every 1x1 or temporal op is a plain matmul.

Shapes: video (B, F, 3, H, W) in [-1, 1]  <->  latent (B, C, F', H/s, W/s) with F' = (F - 1) / 4 + 1.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

TEMPORAL_COMPRESSION = 4
#: The layout of the weights. Saved inside them (the ``format_version`` buffer); raise it when that changes.
FORMAT = 2


def on_frames(op, x: torch.Tensor) -> torch.Tensor:
    """Apply a (N, C, H, W) -> (N, C', H', W') op to every frame of (B, F, H, W, C): -> (B, F, H', W', C')."""
    b, f, h, w, c = x.shape
    y = op(x.reshape(b * f, h, w, c).permute(0, 3, 1, 2))  # a channels-last view, no copy
    return y.permute(0, 2, 3, 1).reshape(b, f, *y.shape[2:], y.shape[1])


def space_to_depth(x: torch.Tensor) -> torch.Tensor:
    """(B, F, H, W, C) -> (B, F, H/2, W/2, 4C), channels ordered (c, dy, dx) as ``pixel_unshuffle``'s."""
    b, f, h, w, c = x.shape
    return x.reshape(b, f, h // 2, 2, w // 2, 2, c).permute(0, 1, 2, 4, 6, 3, 5).reshape(b, f, h // 2, w // 2, 4 * c)


def depth_to_space(x: torch.Tensor) -> torch.Tensor:
    """(B, F, H, W, 4C) with channels (c, dy, dx) -> (B, F, C, 2H, 2W): :func:`space_to_depth` undone, as a video."""
    b, f, h, w, c4 = x.shape
    return x.view(b, f, h, w, c4 // 4, 2, 2).permute(0, 1, 4, 2, 5, 3, 6).reshape(b, f, c4 // 4, 2 * h, 2 * w)


def channel_mean(x: torch.Tensor, channels: int) -> torch.Tensor:
    """(..., C) -> (..., channels): means of consecutive channel groups, or repeats when channels > C."""
    c = x.shape[-1]
    if channels >= c:
        return x.repeat_interleave(channels // c, dim=-1)
    return x.view(*x.shape[:-1], channels, c // channels).mean(-1)


class FrameConv(nn.Conv2d):
    """A 2D convolution of every frame: (B, F, H, W, Ci) -> (B, F, H', W', Co)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return on_frames(super().forward, x)


class FrameNorm(nn.GroupNorm):
    """GroupNorm of every frame on its own: (B, F, H, W, C) -> same (no mixing across time)."""

    def __init__(self, channels: int):
        super().__init__(min(8, channels), channels, eps=1e-6)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return on_frames(super().forward, x)


class CausalTemporalConv(nn.Linear):
    """(B, F, H, W, Ci) -> (B, F, H, W, Co): output frame t = a linear map of frames t-kt+1 .. t (before 0: frame 0)."""

    def __init__(self, cin: int, cout: int, kt: int = 3):
        super().__init__(kt * cin, cout)
        self.kt = kt

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f, kt = x.shape[1], self.kt
        padded = torch.cat([x[:, :1].expand(-1, kt - 1, -1, -1, -1), x], dim=1)
        taps = torch.cat([padded[:, j : j + f] for j in range(kt)], dim=-1)  # (B, F, H, W, kt*Ci), oldest first
        return super().forward(taps)


class ResBlock(nn.Module):
    """norm-SiLU-conv3x3 twice, then a causal temporal conv, with a skip: (B, F, H, W, C) -> same."""

    def __init__(self, channels: int):
        super().__init__()
        self.norm1, self.conv1 = FrameNorm(channels), FrameConv(channels, channels, 3, padding=1)
        self.norm2, self.conv2 = FrameNorm(channels), FrameConv(channels, channels, 3, padding=1)
        self.temporal = CausalTemporalConv(channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        return x + self.temporal(h)


class TimeDown(nn.Linear):
    """(B, 1 + 2n, H, W, C) -> (B, 1 + n, H, W, C): frame 0 paired with itself, frames (2k-1, 2k) stacked, mixed.

    Initialised to the mean of the pair.
    """

    def __init__(self, channels: int):
        super().__init__(2 * channels, channels)
        with torch.no_grad():
            self.weight.copy_(0.5 * torch.eye(channels).repeat(1, 2))
            self.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.cat([x[:, :1], x], dim=1)
        b, f, h, w, c = x.shape
        pairs = x.view(b, f // 2, 2, h, w, c).permute(0, 1, 3, 4, 2, 5).reshape(b, f // 2, h, w, 2 * c)
        return super().forward(pairs)


class TimeUp(nn.Linear):
    """(B, 1 + n, H, W, C) -> (B, 1 + 2n, H, W, C): every frame's channels -> two frames; frame 0 keeps the later.

    Initialised to a repeat of the frame.
    """

    def __init__(self, channels: int):
        super().__init__(channels, 2 * channels)
        with torch.no_grad():
            self.weight.copy_(torch.eye(channels).repeat(2, 1))
            self.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, f, h, w, c = x.shape
        y = super().forward(x).view(b, f, h, w, 2, c).permute(0, 1, 4, 2, 3, 5).reshape(b, 2 * f, h, w, c)
        return y[:, 1:]


class Down(nn.Module):
    """Stride-2 conv of every frame plus a space-to-channel mean: (B, F, H, W, Ci) -> (B, F, H/2, W/2, Co)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = FrameConv(cin, cout, 3, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv(x)
        return y + channel_mean(space_to_depth(x), y.shape[-1])


class Up(nn.Module):
    """Nearest 2x upsampling of every frame, then a conv plus a channel mean: (B, F, H, W, Ci) -> (B, F, 2H, 2W, Co)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = FrameConv(cin, cout, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = on_frames(lambda y: F.interpolate(y, scale_factor=2, mode="nearest"), x)
        y = self.conv(x)
        return y + channel_mean(x, y.shape[-1])


class CausalVideoAutoencoder(nn.Module):
    """Causal factorised-conv encoder/decoder; ``spatial_compression`` 4 or 8, temporal compression 4.

    Levels below the 2x space-to-depth stem (H/2, H/4 [, H/8]) have ``channels * (2, 4, 8)[level]``
    channels and one ResBlock each; the two temporal 2x steps are at the first two levels.
    """

    def __init__(
        self, latent_channels: int = 4, channels: int = 32, spatial_compression: int = 4, kl_weight: float = 1e-4
    ):
        super().__init__()
        if spatial_compression not in (4, 8):
            raise ValueError(f"spatial_compression must be 4 or 8, got {spatial_compression}")
        levels = {4: 2, 8: 3}[spatial_compression]
        widths = [channels * m for m in (2, 4, 8)[:levels]]
        temporal = [i < 2 for i in range(levels)]
        self.latent_channels, self.spatial_compression, self.kl_weight = latent_channels, spatial_compression, kl_weight

        self.enc_in = FrameConv(12, widths[0], 3, padding=1)
        self.enc = nn.ModuleList()
        for i in range(levels):
            down = [Down(widths[i - 1], widths[i])] if i else []
            self.enc.append(nn.Sequential(*down, *([TimeDown(widths[i])] if temporal[i] else []), ResBlock(widths[i])))
        top = widths[-1]
        self.enc_out = nn.Sequential(FrameNorm(top), nn.SiLU(), FrameConv(top, 2 * latent_channels, 3, padding=1))

        self.dec_in = FrameConv(latent_channels, top, 3, padding=1)
        self.dec = nn.ModuleList()
        for i in reversed(range(levels)):
            up = [Up(widths[i], widths[i - 1])] if i else []
            self.dec.append(nn.Sequential(ResBlock(widths[i]), *([TimeUp(widths[i])] if temporal[i] else []), *up))
        self.dec_out = nn.Sequential(FrameNorm(widths[0]), nn.SiLU(), FrameConv(widths[0], 12, 3, padding=1))
        with torch.no_grad():  # ICNR: the four pixels of a 2x2 block start with the same weights
            conv = self.dec_out[-1]
            conv.weight.copy_(conv.weight[::4].repeat_interleave(4, dim=0))
            conv.bias.copy_(conv.bias[::4].repeat_interleave(4))

        # running std of the posterior means (EMA with bias correction), updated by loss() in training
        self.register_buffer("latent_std_ema", torch.zeros(()))
        self.register_buffer("latent_std_steps", torch.zeros((), dtype=torch.long))
        self.register_buffer("format_version", torch.tensor(FORMAT))

    # ------------------------------------------------------------------ shapes
    @staticmethod
    def latent_frames(frames: int) -> int:
        if (frames - 1) % TEMPORAL_COMPRESSION:
            raise ValueError(f"the causal autoencoder needs 1 + 4k frames (5, 9, 17, ...), got {frames}")
        return (frames - 1) // TEMPORAL_COMPRESSION + 1

    @property
    def latent_scale(self) -> torch.Tensor:
        """1 / (latent std) once trained; 1 before any training step."""
        n = self.latent_std_steps.item()
        if n == 0:
            return torch.ones((), device=self.latent_std_ema.device)
        std = self.latent_std_ema / (1 - 0.99**n)
        return 1.0 / std.clamp_min(1e-4)

    @staticmethod
    def format_error(state: dict[str, torch.Tensor], prefix: str = "") -> str | None:
        """Why saved weights ``state`` (keys under ``prefix``) are of another format than this one; None if not.

        Weights without a ``format_version`` are format 1; ``state`` with no tensor under ``prefix`` has
        no autoencoder to judge (None: the caller's own check reports what is missing).
        """
        saved = state.get(f"{prefix}format_version")
        if saved is None and not any(k.startswith(prefix) for k in state):
            return None
        version = 1 if saved is None else int(saved)
        if version == FORMAT:
            return None
        return (
            f"the autoencoder weights are format {version} and this cogrobot builds format {FORMAT} "
            "(the architecture changed); retrain them with 'cogrobot train autoencoder' (and the generators on them)"
        )

    # ------------------------------------------------------------------ encode / decode
    def posterior(self, video: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, F, 3, H, W) -> mean, logvar (B, C, F', h, w) of the unscaled posterior."""
        s = self.spatial_compression
        if video.shape[-1] % s or video.shape[-2] % s:
            raise ValueError(f"frame size {tuple(video.shape[-2:])} is not divisible by {s}")
        self.latent_frames(video.shape[1])
        x = self.enc_in(space_to_depth(video.permute(0, 1, 3, 4, 2)))  # (B, F, H/2, W/2, c0)
        for block in self.enc:
            x = block(x)  # (B, F', H/2^(i+1), W/2^(i+1), c_i)
        mean, logvar = self.enc_out(x).permute(0, 4, 1, 2, 3).chunk(2, dim=1)  # (B, C, F', h, w) each
        return mean, logvar.clamp(-30.0, 20.0)

    def encode(self, video: torch.Tensor) -> torch.Tensor:
        """(B, F, 3, H, W) in [-1, 1] -> (B, C, F', h, w) latent scaled to about unit variance (posterior mean)."""
        return self.posterior(video)[0] * self.latent_scale

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """(B, C, F', h, w) scaled latent -> (B, F, 3, H, W) video (not clamped)."""
        return self._decode_raw(latent / self.latent_scale)

    def _decode_raw(self, z: torch.Tensor) -> torch.Tensor:
        x = self.dec_in(z.permute(0, 2, 3, 4, 1))  # (B, F', h, w, c)
        for block in self.dec:
            x = block(x)
        return depth_to_space(self.dec_out(x))  # (B, F, H/2, W/2, 12) -> (B, F, 3, H, W)

    # ------------------------------------------------------------------ training
    def loss(self, video: torch.Tensor) -> torch.Tensor:
        """Scalar: L1 + MSE reconstruction of (B, F, 3, H, W) in [-1, 1] + kl_weight * KL(posterior || N(0, 1))."""
        mean, logvar = self.posterior(video)
        z = mean + torch.randn_like(mean) * torch.exp(0.5 * logvar)
        recon = self._decode_raw(z)
        rec = (recon - video).abs().mean() + F.mse_loss(recon, video)
        kl = 0.5 * (mean.pow(2) + logvar.exp() - 1.0 - logvar).mean()
        if self.training and torch.is_grad_enabled():
            with torch.no_grad():
                self.latent_std_ema.mul_(0.99).add_(0.01 * mean.float().std())
                self.latent_std_steps.add_(1)
        return rec + self.kl_weight * kl

    def forward(self, video: torch.Tensor) -> torch.Tensor:
        """Same as :meth:`loss`, so a DDP wrapper around the autoencoder trains it through ``__call__``."""
        return self.loss(video)
