"""A diffusion transformer over spatio-temporal latent patches (DiT, Peebles & Xie 2023, for video).

- Patches: p x p spatial patches of every latent frame (no temporal patching: the causal autoencoder
  already compresses time 4x), a fixed 3D sin-cos position embedding (:func:`cogrobot.nn.sincos_3d`).
- Timestep: adaLN-Zero (DiT): every block's LayerNorms are shifted, scaled and gated by a vector made
  from the timestep embedding plus the masked mean of the text tokens; gates start at zero.
- Text: the context tokens (projected text, then any conditioner tokens) join each block's
  self-attention as extra keys and values (one softmax over video and context, as CogVideoX's joint
  attention, but the context is not updated by the blocks: cheaper, and padding is masked out).

Shapes: x (B, Cin, F, H, W), t (B,), text (B, L, Dt), text_mask (B, L) bool, tokens (B, N, D) or None
-> (B, Cout, F, H, W). D = ``hidden_size``.

Speed (docs/models.md, benchmarks/bench_generator.py): what depends only on the text and the
conditioner tokens is computed once (:meth:`VideoDiT.prepare`) and shared by every timestep of a sample
(with each block's context keys/values); the patch embedding, the blocks and the output layer
(:meth:`VideoDiT._core`) run eagerly or through ``torch.compile`` (Inductor), one graph for every
VideoDiT of a shape, parameters as inputs (state-dict names, EMA and checkpoints are untouched).
:func:`cogrobot.runtime.compile_mode` decides: ``off``; ``on`` (training and sampling); ``auto``
(the default) compiles a training once it has done :data:`COMPILE_AFTER_TRAIN_MACS` multiply-adds in
eager steps, and sampling once the model has run :data:`COMPILE_AFTER_EVALUATIONS` eager evaluations
(both counted, not timed: a process's numbers do not depend on the machine's load), so a short run
never pays the compile and a long one earns it back. A job that knows its number of plans
(``cogrobot eval``, a goal cache) sets the mode once for all of them instead
(:func:`cogrobot.runtime.planned_compile`): compiled kernels round differently (about 1e-5), which can
change an action. A compile that fails warns once
and the process stays eager. On a CPU with native bf16 (AVX512-BF16, AMX) the core runs under bf16
autocast (:func:`cogrobot.runtime.bf16_autocast`); elsewhere it stays float32.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from cogrobot import runtime
from cogrobot.nn import gelu_tanh, patchify, sincos, sincos_3d, unpatchify

#: name -> (hidden_size, depth, heads, autoencoder channels)
PRESETS: dict[str, tuple[int, int, int, int]] = {
    "tiny": (32, 2, 2, 8),  # tests
    "small": (256, 4, 4, 16),  # trains on a CPU; sized for a 10+10-step plan under 1 s (bench_generator.py)
    "medium": (384, 8, 6, 32),
    "base": (512, 12, 8, 64),  # a GPU
}


#: ``auto`` compile: multiply-adds of eager training steps (per model, in this process; :meth:`VideoDiT.train_macs`)
#: after which the training compiles. Ski rental: compiling costs C (about 30-80 s on a 2-core Xeon) and saves
#: a fraction s of each later step (0.15-0.2 at one thread), so waiting C / s (about 300 s) keeps the total
#: within twice the best choice made knowing the run's length in advance. Counted in work rather than seconds
#: so that when a run switches does not depend on the machine's load: 1.5e13 is about 330 steps of dit-small
#: at 64 px, batch 8 (45.6 GMAC and 0.87 s a step eager at one thread on a 2-core EPYC, 300 s).
COMPILE_AFTER_TRAIN_MACS = 1.5e13
#: ``auto`` compile of sampling: eager denoiser evaluations (per model, in this process) after which its
#: sampling compiles; about 300 s of dit-small's at 64 px (about 42 ms each at one thread).
COMPILE_AFTER_EVALUATIONS = 7000
_COMPILED: dict = {"fn": None}


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """(B, N, D) modulated by (B, 1, D) shift and scale (adaLN)."""
    return x * (1 + scale) + shift


class TimestepEmbedder(nn.Module):
    """(B,) diffusion timesteps -> (B, D): sinusoidal features through a 2-layer MLP."""

    def __init__(self, dim: int, freq_dim: int = 256):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(sincos(t, self.freq_dim).to(self.mlp[0].weight.dtype))


class DiTBlock(nn.Module):
    """adaLN-Zero block: attention over [video tokens; context] keys/values, then an MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        if dim % heads:
            raise ValueError(f"hidden size {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.norm_ctx = nn.LayerNorm(dim, eps=1e-6)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.kv_ctx = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        nn.init.zeros_(self.ada[1].weight)
        nn.init.zeros_(self.ada[1].bias)

    def context_kv(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Context tokens (B, L, D) -> this block's keys and values of them, (B, h, L, dh) each."""
        b, _, d = ctx.shape
        kc, vc = self.kv_ctx(self.norm_ctx(ctx)).view(b, -1, 2, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        return kc, vc

    def forward(
        self,
        x: torch.Tensor,
        c: torch.Tensor,
        ctx: torch.Tensor,
        mask: torch.Tensor | None,
        kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """x (B, N, D), c (B, D), ctx (B, L, D), mask (B, 1, 1, N + L) or None; ``kv``: :meth:`context_kv` of ctx."""
        b, n, d = x.shape
        h, dh = self.heads, d // self.heads
        shift1, scale1, gate1, shift2, scale2, gate2 = self.ada(c)[:, None].chunk(6, dim=-1)  # (B, 1, D) each
        q, k, v = self.qkv(modulate(self.norm1(x), shift1, scale1)).view(b, n, 3, h, dh).permute(2, 0, 3, 1, 4)
        kc, vc = self.context_kv(ctx) if kv is None else kv  # (B, h, L, dh)
        k, v = torch.cat([k, kc], dim=2), torch.cat([v, vc], dim=2)  # (B, h, N + L, dh)
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # (B, h, N, dh)
        x = x + gate1 * self.proj(a.transpose(1, 2).reshape(b, n, d))
        hidden = gelu_tanh(self.mlp[0](modulate(self.norm2(x), shift2, scale2)))  # = self.mlp's GELU
        return x + gate2 * self.mlp[2](hidden)


class FinalLayer(nn.Module):
    """adaLN, then a zero-initialised linear map to p*p*Cout values per token."""

    def __init__(self, dim: int, patch: int, out_channels: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))
        self.linear = nn.Linear(dim, patch * patch * out_channels)
        for layer in (self.ada[1], self.linear):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale = self.ada(c)[:, None].chunk(2, dim=-1)
        return self.linear(modulate(self.norm(x), shift, scale))


@dataclass
class DiTContext:
    """What every denoiser step of one sample shares (:meth:`VideoDiT.prepare`): it depends on the text only."""

    c_text: torch.Tensor  # (B, D) pooled text through text_pool, added to the timestep embedding
    ctx: torch.Tensor  # (B, L', D) projected text, then conditioner tokens
    mask: torch.Tensor | None  # (B, 1, 1, N + L') keys attended to (video tokens and real context); None = all
    kv: list[tuple[torch.Tensor, torch.Tensor]] | None = None  # per block: context_kv(ctx), when cached
    compiled: bool = False  # run the compiled core


class VideoDiT(nn.Module):
    """The denoiser of ``dit-small``: latent (+ condition channels) and context -> predicted noise."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        latent_size: tuple[int, int, int],
        text_dim: int,
        hidden_size: int = 256,
        depth: int = 6,
        heads: int = 4,
        mlp_ratio: float = 4.0,
        patch_size: int = 2,
    ):
        super().__init__()
        f, h, w = latent_size
        p = patch_size
        if h % p or w % p:
            raise ValueError(f"latent size {h}x{w} is not divisible by patch size {p}")
        self.in_channels, self.out_channels, self.patch = in_channels, out_channels, p
        self.latent_size = latent_size
        self.x_embed = nn.Linear(in_channels * p * p, hidden_size)
        self.register_buffer("pos", sincos_3d(f, h // p, w // p, hidden_size)[None], persistent=False)
        self.t_embed = TimestepEmbedder(hidden_size)
        self.text_proj = nn.Linear(text_dim, hidden_size)
        self.text_pool = nn.Sequential(nn.SiLU(), nn.Linear(hidden_size, hidden_size))
        self.blocks = nn.ModuleList(DiTBlock(hidden_size, heads, mlp_ratio) for _ in range(depth))
        self.final = FinalLayer(hidden_size, p, out_channels)
        self._eager_train_macs = 0.0  # auto compile: the eager training steps' multiply-adds so far
        self._eager_evaluations = 0  # the eager evaluations outside training (sampling) so far

    def forward(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        text: torch.Tensor,
        text_mask: torch.Tensor,
        tokens: torch.Tensor | None = None,
    ) -> torch.Tensor:
        return self.run(x, t, self.prepare(text, text_mask, tokens))

    def prepare(
        self, text: torch.Tensor, text_mask: torch.Tensor, tokens: torch.Tensor | None = None, *, cache_kv: bool = False
    ) -> DiTContext:
        """The timestep-independent part: text (B, L, Dt), mask (B, L), tokens (B, N_c, D) -> :class:`DiTContext`.

        ``cache_kv`` also computes every block's context keys/values (for a sampling loop, under no_grad).
        """
        compiled = self._use_compiled(text.shape[0], text.shape[1] + (0 if tokens is None else tokens.shape[1]))
        txt = self.text_proj(text)  # (B, L, D)
        m = text_mask.to(txt.dtype)[..., None]
        pooled = (txt * m).sum(1) / m.sum(1).clamp_min(1.0)  # (B, D)
        ctx, ctx_mask = txt, text_mask.bool()
        if tokens is not None:
            ctx = torch.cat([txt, tokens.to(txt.dtype)], dim=1)  # (B, L + N_c, D)
            ctx_mask = torch.cat([ctx_mask, ctx_mask.new_ones(tokens.shape[:2])], dim=1)
        if not compiled:  # drop context slots that are padding in every row: same result, less work
            used = ctx_mask.any(0)  # (the compiled core keeps one shape: padding is masked instead)
            if not bool(used.all()):
                ctx, ctx_mask = ctx[:, used], ctx_mask[:, used]
        mask = None
        if compiled or not bool(ctx_mask.all()):  # attend to all video tokens and the real context tokens
            keep = torch.cat([ctx_mask.new_ones(ctx_mask.shape[0], self.pos.shape[1]), ctx_mask], dim=1)
            mask = keep[:, None, None, :]  # (B, 1, 1, N + L') broadcast over heads and queries
        kv = None
        if cache_kv:
            with _autocast(ctx):
                kv = [block.context_kv(ctx) for block in self.blocks]
        return DiTContext(self.text_pool(pooled), ctx, mask, kv, compiled)

    def run(self, x: torch.Tensor, t: torch.Tensor, context: DiTContext) -> torch.Tensor:
        """One denoiser evaluation: x (B, Cin, F, H, W), t (B,) with a prepared context -> (B, Cout, F, H, W)."""
        if tuple(x.shape[2:]) != tuple(self.latent_size):
            raise ValueError(f"latent grid {tuple(x.shape[2:])} differs from the configured {tuple(self.latent_size)}")
        c = self.t_embed(t) + context.c_text  # (B, D)
        with _autocast(x):
            if context.compiled and runtime.compile_failure() is None:
                try:
                    return _compiled_core()(self, x, c, context.ctx, context.mask, context.kv)
                except Exception as exc:  # any compiler failure: warn once, stay eager
                    first = (str(exc).strip().splitlines() or [""])[0][:300]
                    runtime.note_compile_failure(f"{type(exc).__name__}: {first}")
                    warnings.warn(
                        f"torch.compile of the DiT failed, running eagerly: {runtime.compile_failure()}", stacklevel=2
                    )
            if self.training and torch.is_grad_enabled():
                return self._core(x, c, context.ctx, context.mask, context.kv)
            self._eager_evaluations += 1
            return self._core(x, c, context.ctx, context.mask, context.kv)

    def _core(self, x, c, ctx, mask, kv):
        """Patch embedding, blocks and output layer: the part torch.compile takes (static shapes)."""
        _, _, f, h, w = x.shape
        x = self.x_embed(patchify(x, self.patch)) + self.pos.to(x.dtype)  # (B, N, D), N = F*H/p*W/p
        for i, block in enumerate(self.blocks):
            x = block(x, c, ctx, mask, None if kv is None else kv[i])  # (B, N, D)
        x = self.final(x, c)  # (B, N, p*p*Cout)
        return unpatchify(x, self.out_channels, f, h, w, self.patch)  # (B, Cout, F, H, W)

    def train_macs(self, batch: int, context: int) -> float:
        """About the multiply-adds of one training step (forward and backward, 3x the forward) of ``batch``
        samples with ``context`` text and conditioner tokens: the blocks' linear layers on every video token
        and their attention over video and context keys."""
        n, d = self.pos.shape[1], self.pos.shape[2]
        linear = sum(m.weight.numel() for m in self.blocks.modules() if isinstance(m, nn.Linear))
        return 3.0 * batch * (n * linear + len(self.blocks) * 2 * n * (n + context) * d)

    def _use_compiled(self, batch: int, context: int) -> bool:
        """Whether this call (``batch`` samples, ``context`` tokens) runs the compiled core (see the module
        docstring for the policy)."""
        if runtime.compile_failure() is not None:
            return False
        mode = runtime.compile_mode()
        if mode != "auto":
            return mode == "on"
        if not (self.training and torch.is_grad_enabled()):  # sampling: its own eager evaluations (see run)
            return self._eager_evaluations >= COMPILE_AFTER_EVALUATIONS
        if self._eager_train_macs >= COMPILE_AFTER_TRAIN_MACS:
            return True
        self._eager_train_macs += self.train_macs(batch, context)  # this step runs eagerly
        return False


def _autocast(x: torch.Tensor):
    """CPU bf16 autocast where the CPU has native bf16 (or COGROBOT_PRECISION=bf16), else a no-op context."""
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=x.device.type == "cpu" and runtime.bf16_autocast())


def _compiled_core():
    """``VideoDiT._core`` through torch.compile, made once per process (shapes and modes get their own graphs)."""
    if _COMPILED["fn"] is None:
        # kernels follow torch.set_num_threads at run time (runtime.rebalance), not the count at compile time
        _COMPILED["fn"] = torch.compile(VideoDiT._core, dynamic=False, options={"cpp.dynamic_threads": True})
    return _COMPILED["fn"]
