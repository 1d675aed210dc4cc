"""``act``: Action Chunking with Transformers (Zhao et al. 2023), the ALOHA benchmark's own baseline.

A conditional VAE over action chunks. Its encoder (training only) reads [CLS, joint state, action chunk]
and gives the posterior q(z | s, a) of a style latent z; its decoder is the policy, a DETR-style
transformer encoder-decoder: the encoder attends over [z, joint state, ResNet-18 feature-map tokens], the
decoder's k learned queries cross-attend to it and each becomes one action of the chunk. Training
minimises L1(chunk, data) + kl_weight * KL(q(z | s, a) || N(0, I)); at inference z = 0 (the prior's mean),
so ``predict`` is deterministic and never runs the CVAE encoder. Not a diffusion model: no noise, no steps.

Shapes (B batch, k = chunk_size, d = hidden_dim, S = image_size, h = w = S / 32, To = 1):
    images (B, 1, 3, S, S) in [0, 1]   state (B, 1, Ds)   -> actions (B, k, Da) in raw units
    CVAE encoder   [CLS | Linear(s) | Linear(a_1..a_k)] (B, k + 2, d) + 1-D sinusoidal positions -> mu, logvar (B, L)
    encoder        [Linear(z) | Linear(s) | Conv1x1(ResNet-18 map) (B, h*w, d)] + [2 learned | 2-D sinusoidal]
    decoder        k queries (learned positions, zero content) x encoder memory -> Linear -> (B, k, Da)

As in DETR (whose transformer ACT reuses) the positions are added to the queries and keys of every
attention layer, not to the values, and the layers are post-norm. State and actions are mapped to [-1, 1]
by the shared min/max normalisers (ACT standardises by mean and std); the L1 is taken in those units.
Deployment runs either :class:`cogrobot.policy.control.TemporalEnsemble` (ACT's temporal ensembling, the
default: ``temporal_ensemble``) or plain receding horizon (``n_action_steps``), see ``cogrobot eval
--temporal-ensemble``. The paper's settings are in docs/policy.md; the defaults here are small, for a CPU.

``goal-act`` (:class:`GoalACTPolicy`) is ACT with a goal image, CogRobot's pi(a | o_t, o_goal) with ACT's long
chunks: the goal frame's h*w feature-map tokens (the shared backbone, or one of its own: ``goal_backbone``) join
the encoder's input with the same 2-D positions plus a learned goal embedding, (B, 2 + 2*h*w, d).
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field, ValidationInfo, field_validator
from torch import nn

from cogrobot.core import GoalPolicy, PolicyBatch
from cogrobot.nn import sincos
from cogrobot.policy.encoders import FEATURE_DIM, ResNet18Encoder
from cogrobot.policy.model import GoalConfig, PolicyConfig, check_finite, check_goal, resize_square
from cogrobot.policy.normalize import MinMaxNormalizer, fit_action_state


class ACTConfig(PolicyConfig):
    image_size: int = Field(
        64, ge=32, description="Side of the square frames (resized to it); the ResNet-18 map is image_size/32 a side."
    )
    encoder_norm: Literal["group", "batch"] = Field(
        "group", description="Norm layers of the ResNet-18: 'group' replaces BatchNorm by GroupNorm, 'batch' keeps it."
    )
    obs_encoder_weights: str | None = Field(
        None,
        description="Local safetensors file of torchvision resnet18 weights for the backbone (ACT: ImageNet); "
        "null = random init. Never downloaded.",
    )
    chunk_size: int = Field(
        32, ge=1, description="k: actions in a predicted chunk, the first for the current step (ACT: 100)."
    )
    n_action_steps: int | None = Field(
        None,
        ge=1,
        description="Without temporal ensembling: actions of each chunk executed before the next prediction "
        "(receding horizon); null = the whole chunk.",
    )
    temporal_ensemble: float | None = Field(
        0.01,
        ge=0,
        description="Deployment: predict a chunk every step and execute the weighted mean of every chunk's action "
        "for that step, weights exp(-m i) with i = 0 the oldest prediction; this is m (ACT: 0.01). "
        "null = receding horizon with n_action_steps. 'cogrobot eval --temporal-ensemble' overrides it.",
    )
    hidden_dim: int = Field(128, ge=2, description="d: width of every transformer token (ACT: 512).")
    nheads: int = Field(
        4,
        ge=1,
        validate_default=True,
        description="Attention heads of every transformer layer; must divide hidden_dim (ACT: 8).",
    )
    enc_layers: int = Field(2, ge=1, description="Layers of the policy's transformer encoder (ACT: 4).")
    dec_layers: int = Field(
        1,
        ge=1,
        description="Layers of the transformer decoder (ACT's command line: 7, of which its code uses only the "
        "first; LeRobot uses 1 to match).",
    )
    vae_enc_layers: int = Field(2, ge=1, description="Layers of the CVAE encoder (training only; ACT: 4).")
    dim_feedforward: int = Field(512, ge=1, description="Hidden width of each layer's feed-forward block (ACT: 3200).")
    latent_dim: int = Field(32, ge=1, description="Size of the style latent z (ACT: 32).")
    kl_weight: float = Field(10.0, ge=0, description="beta: weight of the KL term in the training loss (ACT: 10).")
    dropout: float = Field(0.1, ge=0, lt=1, description="Dropout in the transformer layers, training only (ACT: 0.1).")

    @field_validator("n_action_steps")
    @classmethod
    def _fits_chunk(cls, v: int | None, info: ValidationInfo) -> int | None:
        k = info.data.get("chunk_size")
        if v is not None and k is not None and v > k:
            raise ValueError(f"n_action_steps ({v}) cannot exceed chunk_size ({k})")
        return v

    @field_validator("nheads")
    @classmethod
    def _divides_width(cls, v: int, info: ValidationInfo) -> int:
        d = info.data.get("hidden_dim")
        if d is not None and d % v:
            raise ValueError(f"nheads ({v}) must divide hidden_dim ({d})")
        return v


class GoalACTConfig(ACTConfig, GoalConfig):
    """ACT's fields and the goal fields (goal_horizon, goal_source, goal_cache, goal_augment, ...)."""

    goal_flow: Literal["none"] = Field(
        "none", description="goal-act sees the goal image only (the predicted flow frame is goal-diffusion's)."
    )
    goal_backbone: Literal["shared", "own"] = Field(
        "shared",
        validate_default=True,  # the default 'shared' with goal_encoder_weights is checked too
        description="The goal frame's ResNet-18: 'shared' = the observation's backbone and 1x1 projection (a run "
        "started with --init-from an 'act' run has a trained goal encoder from the first step); 'own' = a second "
        "ResNet-18 and projection (goal_encoder_weights), as the paper's two encoders.",
    )

    @field_validator("goal_backbone")
    @classmethod
    def _weights_need_own(cls, v: str, info: ValidationInfo) -> str:
        if v == "shared" and info.data.get("goal_encoder_weights"):
            raise ValueError(
                "goal_encoder_weights needs goal_backbone 'own' (the 'shared' goal encoder is the observation's)"
            )
        return v


# ---------------------------------------------------------------------------------------- transformer
class _Block(nn.Module):
    """Post-norm residual wrappers and the feed-forward block shared by the encoder and decoder layers."""

    def __init__(self, d: int, heads: int, ff: int, dropout: float, attentions: int):
        super().__init__()
        self.attn = nn.ModuleList(
            nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True) for _ in range(attentions)
        )
        self.norms = nn.ModuleList(nn.LayerNorm(d) for _ in range(attentions + 1))
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ff, d))
        self.drop = nn.Dropout(dropout)

    def attend(self, i: int, x: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return self.norms[i](x + self.drop(self.attn[i](q, k, v, need_weights=False)[0]))

    def feed_forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norms[-1](x + self.drop(self.ff(x)))


class EncoderLayer(_Block):
    """(B, N, d) tokens, (1 | B, N, d) positions -> (B, N, d): self-attention with positions on queries and keys."""

    def __init__(self, d: int, heads: int, ff: int, dropout: float):
        super().__init__(d, heads, ff, dropout, attentions=1)

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        qk = x + pos
        return self.feed_forward(self.attend(0, x, qk, qk, x))


class DecoderLayer(_Block):
    """(B, k, d) queries' content, (1, k, d) their positions, (B, N, d) memory and its positions -> (B, k, d)."""

    def __init__(self, d: int, heads: int, ff: int, dropout: float):
        super().__init__(d, heads, ff, dropout, attentions=2)

    def forward(
        self, x: torch.Tensor, query_pos: torch.Tensor, memory: torch.Tensor, pos: torch.Tensor
    ) -> torch.Tensor:
        qk = x + query_pos
        x = self.attend(0, x, qk, qk, x)
        x = self.attend(1, x, x + query_pos, memory + pos, memory)
        return self.feed_forward(x)


def image_positions(h: int, w: int, d: int, device=None) -> torch.Tensor:
    """(h * w, d) 2-D sinusoidal positions of a feature map, row-major: half the width encodes y, half x."""
    y, x = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return torch.cat([sincos(y.flatten(), d // 2), sincos(x.flatten(), d - d // 2)], dim=-1)


# ---------------------------------------------------------------------------------------- policy
class ACTPolicy(GoalPolicy):
    """Action Chunking with Transformers: CVAE encoder (training) + transformer encoder-decoder over image tokens."""

    name = "act"
    Config = ACTConfig
    with_goal = False
    test_params = {
        "image_size": 32,
        "chunk_size": 8,
        "hidden_dim": 16,
        "nheads": 2,
        "enc_layers": 1,
        "vae_enc_layers": 1,
        "dim_feedforward": 32,
        "latent_dim": 4,
    }

    def __init__(self, config=None, *, action_dim: int = 14, state_dim: int = 14):
        super().__init__(config, action_dim=action_dim, state_dim=state_dim)
        cfg = self.config
        d, k = cfg.hidden_dim, cfg.chunk_size
        layer = (d, cfg.nheads, cfg.dim_feedforward, cfg.dropout)
        # the policy (the CVAE's decoder)
        self.backbone = ResNet18Encoder(cfg.encoder_norm, cfg.obs_encoder_weights, "obs_encoder_weights")
        self.input_proj = nn.Conv2d(FEATURE_DIM, d, kernel_size=1)
        self.state_proj = nn.Linear(state_dim, d)
        self.latent_proj = nn.Linear(cfg.latent_dim, d)
        self.token_pos = nn.Embedding(2, d)  # learned positions of the [z, state] tokens
        self.encoder = nn.ModuleList(EncoderLayer(*layer) for _ in range(cfg.enc_layers))
        self.decoder = nn.ModuleList(DecoderLayer(*layer) for _ in range(cfg.dec_layers))
        self.decoder_norm = nn.LayerNorm(d)
        self.queries = nn.Embedding(k, d)
        self.action_head = nn.Linear(d, action_dim)
        # the CVAE encoder (training only)
        self.cls_token = nn.Embedding(1, d)
        self.vae_state_proj = nn.Linear(state_dim, d)
        self.vae_action_proj = nn.Linear(action_dim, d)
        self.vae_encoder = nn.ModuleList(EncoderLayer(*layer) for _ in range(cfg.vae_enc_layers))
        self.latent_out = nn.Linear(d, 2 * cfg.latent_dim)
        self.register_buffer("vae_pos", sincos(torch.arange(k + 2), d)[None], persistent=False)  # from the config
        # the goal (goal-act): its feature-map tokens join the encoder's, marked by a learned embedding
        if self.with_goal:
            own = cfg.goal_backbone == "own"
            self.goal_backbone = (
                ResNet18Encoder(cfg.encoder_norm, cfg.goal_encoder_weights, "goal_encoder_weights") if own else None
            )
            self.goal_proj = nn.Conv2d(FEATURE_DIM, d, kernel_size=1) if own else None
            self.goal_embed = nn.Embedding(1, d)
        self.action_norm = MinMaxNormalizer(action_dim)
        self.state_norm = MinMaxNormalizer(state_dim)
        for block in (*self.encoder, *self.decoder, *self.vae_encoder):  # DETR's initialisation of its transformer
            for p in block.parameters():
                if p.dim() > 1:
                    nn.init.xavier_uniform_(p)

    @property
    def uses_goal(self) -> bool:
        return self.with_goal

    @property
    def obs_steps(self) -> int:
        return 1

    @property
    def action_steps(self) -> int:
        return self.config.chunk_size

    @property
    def image_size(self) -> int:
        return self.config.image_size

    def set_normalizer(self, stats: dict[str, torch.Tensor]) -> None:
        fit_action_state(self.action_norm, self.state_norm, stats)

    # ------------------------------------------------------------------ inputs
    def _checked(self, images: torch.Tensor | None, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 1, 3, H, W), (B, 1, Ds) -> frames (B, 3, S, S) and normalised state (B, Ds); one-line errors."""
        if images is None:
            raise ValueError(f"policy '{self.name}' needs images (B, 1, 3, H, W), got None")
        if images.ndim != 5 or images.shape[1:3] != (1, 3):
            raise ValueError(f"images must be (B, 1, 3, H, W), got {tuple(images.shape)}")
        b = images.shape[0]
        if state.shape != (b, 1, self.state_dim):
            raise ValueError(f"state must be ({b}, 1, {self.state_dim}), got {tuple(state.shape)}")
        return resize_square(images[:, 0], self.config.image_size), self.state_norm.normalize(state[:, 0])

    def _goal_frames(self, goal: torch.Tensor | None, b: int) -> torch.Tensor | None:
        """goal (B, 3, H, W) -> (B, 3, S, S) for goal-act (a one-line error when missing or misshaped); None for act."""
        if not self.with_goal:
            return None
        check_goal(self.name, goal, b)
        return resize_square(goal, self.config.image_size)

    def _check_actions(self, actions: torch.Tensor) -> None:
        k = self.config.chunk_size
        if actions.ndim != 3 or actions.shape[1:] != (k, self.action_dim):
            raise ValueError(f"actions must be (B, {k}, {self.action_dim}), got {tuple(actions.shape)}")

    # ------------------------------------------------------------------ the two halves
    def posterior(self, state: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """CVAE encoder: normalised state (B, Ds), chunk (B, k, Da) -> mu, logvar (B, latent_dim) of q(z | s, a)."""
        b = state.shape[0]
        tokens = torch.cat(
            [
                self.cls_token.weight.expand(b, 1, -1),
                self.vae_state_proj(state)[:, None],
                self.vae_action_proj(actions),
            ],
            dim=1,
        )  # (B, k + 2, d)
        for layer in self.vae_encoder:
            tokens = layer(tokens, self.vae_pos)
        mu, logvar = self.latent_out(tokens[:, 0]).chunk(2, dim=-1)
        return mu, logvar

    def decode(
        self, frames: torch.Tensor, state: torch.Tensor, z: torch.Tensor, goal: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The policy: frames (B, 3, S, S), normalised state (B, Ds), z (B, L) [, goal-act's goal frames
        (B, 3, S, S)] -> normalised chunk (B, k, Da)."""
        b = frames.shape[0]
        if goal is not None and self.goal_backbone is None:  # one backbone pass over frames and goals
            both = self.input_proj(self.backbone.feature_map(torch.cat([frames, goal])))
            fmap, gmap = both[:b], both[b:]
        else:
            fmap = self.input_proj(self.backbone.feature_map(frames))  # (B, d, h, w)
            gmap = None if goal is None else self.goal_proj(self.goal_backbone.feature_map(goal))
        _, d, h, w = fmap.shape
        grid = image_positions(h, w, d, fmap.device).to(fmap.dtype)
        parts = [self.latent_proj(z)[:, None], self.state_proj(state)[:, None], fmap.flatten(2).transpose(1, 2)]
        pos = [self.token_pos.weight, grid]
        if gmap is not None:  # + the goal's h*w tokens: the same 2-D positions plus the goal embedding
            parts.append(gmap.flatten(2).transpose(1, 2))
            pos.append(grid + self.goal_embed.weight)
        tokens = torch.cat(parts, dim=1)  # (B, 2 + h*w [+ h*w], d)
        pos = torch.cat(pos)[None]
        for layer in self.encoder:
            tokens = layer(tokens, pos)
        query_pos = self.queries.weight[None]  # (1, k, d)
        x = torch.zeros(b, *query_pos.shape[1:], device=fmap.device, dtype=fmap.dtype)
        for layer in self.decoder:
            x = layer(x, query_pos, tokens, pos)
        return self.action_head(self.decoder_norm(x))

    # ------------------------------------------------------------------ training
    def loss_terms(self, batch: PolicyBatch, *, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """``l1`` (reconstruction, normalised units), ``kl`` (summed over z, mean over the batch) and
        ``loss`` = l1 + kl_weight * kl, with z drawn from the posterior by the reparameterisation."""
        frames, state = self._checked(batch.images, batch.state)
        goal = self._goal_frames(batch.goal, frames.shape[0])
        self._check_actions(batch.actions)
        actions = self.action_norm.normalize(batch.actions)
        mu, logvar = self.posterior(state, actions)
        rng_device = mu.device if generator is None else generator.device
        eps = torch.randn(mu.shape, generator=generator, device=rng_device, dtype=mu.dtype).to(mu.device)
        z = mu + torch.exp(0.5 * logvar) * eps
        l1 = (self.decode(frames, state, z, goal) - actions).abs().mean()
        kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()
        return {"l1": l1, "kl": kl, "loss": l1 + self.config.kl_weight * kl}

    def loss(self, batch: PolicyBatch, *, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.loss_terms(batch, generator=generator)["loss"]

    # ------------------------------------------------------------------ inference
    @torch.inference_mode()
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
        """(B, 1, 3, H, W), (B, 1, Ds) [, goal-act's goal (B, 3, H, W)] -> (B, k, Da) with z = 0 and no dropout
        (in train mode too): deterministic, the CVAE encoder unused; goal_flow, points and generator are ignored
        (and act ignores the goal). Raises NonFiniteActionError on NaN/inf."""
        frames, s = self._checked(images, state)
        goal_frames = self._goal_frames(goal, frames.shape[0])
        z = torch.zeros(frames.shape[0], self.config.latent_dim, device=frames.device, dtype=frames.dtype)
        was_training = self.training
        self.eval()
        try:
            chunk = self.decode(frames, s, z, goal_frames)
        finally:
            self.train(was_training)
        return check_finite(self.name, self.action_norm.unnormalize(chunk), (images, state, goal))


class GoalACTPolicy(ACTPolicy):
    """ACT with a goal image (``goal-act``): the goal frame's feature-map tokens join the transformer encoder's
    input, so the policy is pi(a_t:t+k | o_t, s_t, o_goal) with ACT's long chunks and temporal ensembling. Trained
    on frame t+n, n ~ U{1..goal_horizon} (or planner goals, goal_source), as goal-diffusion; the CVAE encoder is
    unchanged (the style latent still reads only state and actions)."""

    name = "goal-act"
    Config = GoalACTConfig
    with_goal = True
