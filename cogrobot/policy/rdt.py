"""``rdt-small``: an RDT-style diffusion transformer over action tokens (Liu et al. 2024, "RDT-1B"), from scratch.

pi(a_t:t+Ta | o_t-To+1:t of several cameras, q_t-To+1:t, instruction): the action chunk is a sequence of Ta
tokens, denoised by a transformer that attends to image tokens of every camera view, the joint state and the
instruction's text tokens. What it keeps of RDT, at this project's CPU scale:

- **Action tokens**: [state token | Ta noisy action tokens] with 1-D sin-cos positions, updated by the
  blocks' self-attention; the output layer reads the action tokens back (RDT's sequence is [timestep,
  control frequency, state, actions]: here the timestep drives adaLN, and the frequency is fixed per task).
- **Alternating condition injection** (RDT's ACI, ``alternate_conditions``): even blocks attend to the text
  tokens, odd blocks to the image tokens (RDT's order: its first block reads the language, its last the
  images), so neither kind of token crowds out the other; off, every block attends to both. Each block is the
  project's DiT block (:class:`cogrobot.models.dit.DiTBlock`: adaLN-Zero on the diffusion step, the condition
  tokens joining the attention as extra keys and values, not updated).
- **Images**: every view's frames of the To steps go through one shared ResNet-18 (:mod:`cogrobot.policy.encoders`,
  random init or a local file); each cell of its last feature map (S/32 a side) is a token, through an MLP
  adaptor, plus a learned embedding of its view and sin-cos positions of (step, row, column).
- **Text**: the instruction through a frozen text-encoder plugin (:mod:`cogrobot.plugins.text_encoders`; MiniLM,
  bundled, by default; RDT-1B uses T5-v1.1-XXL), its tokens through an MLP adaptor; padding is masked.
- **Diffusion**: the clean chunk is the target (``prediction_type: sample``, as RDT), DDPM noise in training and
  DDIM sampling, the normalisers, the loss and the sampling loop of every policy here
  (:class:`cogrobot.policy.model.ActionDiffusionPolicy`). RDT samples with DPM-Solver++ in 5 steps.

What the real RDT-1B adds is listed in :class:`RDTConfig`'s docstring (and docs/policy.md).

Shapes (B batch, To = n_obs_steps, V = len(extra_views), S = image_size, C = round(crop_ratio S), h = w = the
ResNet map side, D = hidden_size, L = the text encoder's max_tokens):
    images (B, To, 3, H, W), views (B, To, V, 3, H, W) in [0, 1]   state (B, To, Ds)   instruction: B strings
    image tokens (B, To*(1+V)*h*w, D)   text tokens (B, L, D) + mask (B, L)   state token (B, 1, D)
    noisy chunk (B, Ta, Da) -> [state | actions] (B, 1+Ta, D) -> blocks -> (B, Ta, Da) clean chunk
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import torch
from pydantic import Field, ValidationInfo, field_validator
from torch import nn

from cogrobot.core import PolicyBatch, TextEncoder
from cogrobot.core.errors import ConfigError
from cogrobot.models.dit import DiTBlock, FinalLayer, TimestepEmbedder
from cogrobot.nn import sincos, sincos_3d
from cogrobot.policy.encoders import FEATURE_DIM, ResNet18Encoder
from cogrobot.policy.model import ActionDiffusionPolicy, DiffusionConfig, crop_frames


class RDTConfig(DiffusionConfig):
    """``rdt-small``, trained from scratch. What the real RDT-1B (Liu et al. 2024) has and this does not:

    - pretrained, frozen encoders: SigLIP (so400m-patch14-384) for images, 729 tokens per image, and
      T5-v1.1-XXL (4096-d, 1024 tokens) for the instruction; here a ResNet-18 trained with the policy
      (``obs_encoder_weights`` takes a local ResNet-18 file) and a small frozen text encoder (``text_encoder``:
      MiniLM by default; ``{type: t5, model_dir: DIR}`` for a local T5);
    - 1.2 B parameters (28 blocks of width 2048) pretrained on 46 robot datasets (1M+ episodes), then
      fine-tuned on 6K+ bimanual ALOHA episodes; here about 12 M trained on the task's demonstrations alone
      (``cogrobot train policy --init-from DIR`` starts from another training's weights, saved in this
      project's format);
    - the physically interpretable unified action space (128 slots: each robot's joints, grippers, end-effector
      poses and velocities in fixed places, the rest masked), which lets one model serve many robots; here the
      task's own joint-position actions (Da) and states (Ds);
    - chunks of 64 actions, the control frequency as an input token, three camera views (exterior, left and right
      wrist) with missing ones masked, image-history tokens of 2 steps, DPM-Solver++ sampling in 5 steps, a
      nonlinear MLP decoder, QK-norm and RMSNorm. (Nor is this the released RDT-170M, the paper's pretrained
      "RDT (small)"; no RDT weights are read.)
    """

    image_size: int = Field(
        64, ge=16, description="Side of the square frames the image encoder sees; other sizes are resized."
    )
    extra_views: list[str] = Field(
        [],
        description="Cameras seen beside the main one (the run's data.camera in training, the simulator's camera "
        "in closed loop), by name, in this order, e.g. [top, left_wrist, right_wrist] (aloha) or [agentview, "
        "robot0_eye_in_hand, robot1_eye_in_hand] (robosuite): the episodes must hold them (cogrobot sim demos "
        "--extra-cameras) and cogrobot eval renders them (the simulator's extra_cameras). [] = the main camera only.",
    )
    encoder_norm: Literal["group", "batch"] = Field(
        "group", description="Norm layers of the ResNet-18: 'group' replaces BatchNorm by GroupNorm, 'batch' keeps it."
    )
    obs_encoder_weights: str | None = Field(
        None,
        description="Local safetensors file of torchvision resnet18 weights for the shared image encoder; "
        "null = random init. Never downloaded.",
    )
    crop_ratio: float = Field(
        0.9,
        gt=0,
        le=1,
        description="Augmentation: each frame is cropped to round(ratio * image_size), at a random place per "
        "frame in training and in the centre at inference; 1 = no crop.",
    )
    hidden_size: int = Field(128, ge=8, description="D: width of every token in the transformer (RDT-1B: 2048).")
    depth: int = Field(4, ge=1, description="Transformer blocks (RDT-1B: 28).")
    heads: int = Field(
        4, ge=1, validate_default=True, description="Attention heads per block; must divide hidden_size (RDT-1B: 32)."
    )
    mlp_ratio: float = Field(4.0, gt=0, description="Width of each block's MLP as a multiple of hidden_size.")
    alternate_conditions: bool = Field(
        True,
        validate_default=True,
        description="RDT's alternating condition injection: even blocks attend to the text tokens, odd blocks to "
        "the image tokens, as in RDT (needs depth >= 2); false = every block attends to both.",
    )
    text_encoder: dict[str, Any] = Field(
        {"type": "minilm"},
        description="Text-encoder plugin for the instruction, {type: NAME, FIELD: VALUE...} (frozen; built by name "
        "with the policy, stored by name in its checkpoint, not in its weights): {type: minilm} (bundled, offline) "
        "or {type: t5, model_dir: DIR} (a local T5 encoder, as RDT-1B's T5-XXL). Set it whole: "
        "--set 'policy.text_encoder={type: minilm, max_tokens: 16}'.",
    )
    prediction_type: Literal["epsilon", "sample"] = Field(
        "sample",
        description="What the transformer predicts: the clean chunk ('sample', RDT's choice) or the noise ('epsilon').",
    )

    @field_validator("heads")
    @classmethod
    def _divides_width(cls, v: int, info: ValidationInfo) -> int:
        width = info.data.get("hidden_size")
        if width is not None and width % v:
            raise ValueError(f"heads ({v}) must divide hidden_size ({width})")
        return v

    @field_validator("alternate_conditions")
    @classmethod
    def _both_reach(cls, v: bool, info: ValidationInfo) -> bool:
        if v and info.data.get("depth") == 1:
            raise ValueError("alternate_conditions needs depth >= 2 (one block for the images, one for the text)")
        return v

    @field_validator("extra_views")
    @classmethod
    def _distinct(cls, v: list[str]) -> list[str]:
        dup = sorted({c for c in v if v.count(c) > 1})
        if dup:
            raise ValueError(f"extra_views names camera '{dup[0]}' more than once")
        return v

    @field_validator("text_encoder")
    @classmethod
    def _deterministic(cls, v: dict[str, Any]) -> dict[str, Any]:
        if not isinstance(v.get("type"), str):
            raise ValueError("text_encoder needs a 'type': the text-encoder plugin's name, e.g. {type: minilm}")
        if v.get("tiny_random"):
            raise ValueError(
                "text_encoder: tiny_random draws new weights every time it is built, so a saved policy would "
                "read other embeddings when loaded; use minilm or a local model"
            )
        return v


def _adaptor(cin: int, dim: int) -> nn.Sequential:
    """RDT's condition adaptors ('mlp2x_gelu'): Linear, GELU, Linear."""
    return nn.Sequential(nn.Linear(cin, dim), nn.GELU(approximate="tanh"), nn.Linear(dim, dim))


@dataclass
class TokenCondition:
    """The denoiser's condition, the same for every denoising step of a chunk."""

    image: torch.Tensor  # (B, Li, D) image tokens of every view and step
    text: torch.Tensor  # (B, L, D) instruction tokens
    text_mask: torch.Tensor  # (B, L) bool, True = a real token
    state: torch.Tensor  # (B, 1, D) the state token


class ActionTokenDenoiser(nn.Module):
    """(B, Ta, Da) noisy normalised chunk, (B,) steps, a :class:`TokenCondition` -> (B, Ta, Da)."""

    def __init__(
        self, action_dim: int, horizon: int, dim: int, depth: int, heads: int, mlp_ratio: float, alternate: bool
    ):
        super().__init__()
        self.alternate = alternate
        self.action_in = nn.Linear(action_dim, dim)
        self.register_buffer("pos", sincos(torch.arange(horizon + 1), dim)[None], persistent=False)  # (1, 1+Ta, D)
        self.t_embed = TimestepEmbedder(dim)
        self.blocks = nn.ModuleList(DiTBlock(dim, heads, mlp_ratio) for _ in range(depth))
        self.final = FinalLayer(dim, 1, action_dim)

    def contexts(self, cond: TokenCondition) -> list[tuple[torch.Tensor, torch.Tensor | None]]:
        """Per block: the condition tokens it attends to (B, L_i, D) and their key mask (B, L_i) or None (all)."""
        if not self.alternate:
            keys = torch.cat([cond.text_mask.new_ones(cond.image.shape[:2]), cond.text_mask], dim=1)
            return [(torch.cat([cond.image, cond.text], dim=1), keys)] * len(self.blocks)
        return [(cond.text, cond.text_mask) if i % 2 == 0 else (cond.image, None) for i in range(len(self.blocks))]

    def context_kv(self, cond: TokenCondition) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Every block's keys and values of its condition tokens: computed once per chunk when sampling."""
        return [block.context_kv(ctx) for block, (ctx, _) in zip(self.blocks, self.contexts(cond))]

    def forward(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        cond: TokenCondition,
        kv: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
    ) -> torch.Tensor:
        b, n = x.shape[0], x.shape[1] + 1
        h = torch.cat([cond.state, self.action_in(x)], dim=1) + self.pos  # (B, 1+Ta, D)
        c = self.t_embed(t)  # (B, D)
        for i, (block, (ctx, keys)) in enumerate(zip(self.blocks, self.contexts(cond))):
            mask = None if keys is None else torch.cat([keys.new_ones(b, n), keys], dim=1)[:, None, None, :]
            h = block(h, c, ctx, mask, None if kv is None else kv[i])  # (B, 1+Ta, D)
        return self.final(h[:, 1:], c)  # (B, Ta, Da)


class RDTPolicy(ActionDiffusionPolicy):
    """RDT-style diffusion transformer over action tokens, conditioned on several views, the state and the text."""

    name = "rdt-small"
    Config = RDTConfig
    test_params = {
        "image_size": 16,
        "horizon": 8,
        "n_action_steps": 4,
        "train_timesteps": 20,
        "inference_steps": 2,
        "extra_views": ["wrist"],
        "hidden_size": 32,
        "depth": 2,
        "heads": 2,
        "text_encoder": {"type": "minilm", "max_tokens": 8},
    }

    def __init__(
        self, config=None, *, action_dim: int = 14, state_dim: int = 14, text_encoder: TextEncoder | None = None
    ):
        super().__init__(config, action_dim=action_dim, state_dim=state_dim)
        cfg = self.config
        want = cfg.text_encoder["type"]
        if text_encoder is None or text_encoder.name != want:
            got = "none" if text_encoder is None else f"'{text_encoder.name}'"
            raise ConfigError(
                f"policy '{self.name}' is built with its text encoder '{want}' (field 'text_encoder'), got {got}: "
                "build it with cogrobot.assembler.build_policy, which makes one"
            )
        self.text_encoder = text_encoder  # frozen, not a submodule: not in the state dict
        d = cfg.hidden_size
        self.obs_encoder = ResNet18Encoder(cfg.encoder_norm, cfg.obs_encoder_weights, "obs_encoder_weights")
        self.image_adaptor = _adaptor(FEATURE_DIM, d)
        self.view_embed = nn.Parameter(torch.randn(1 + len(cfg.extra_views), d) * 0.02)  # main camera, then views
        self.text_adaptor = _adaptor(text_encoder.dim, d)
        self.state_adaptor = _adaptor(cfg.n_obs_steps * state_dim, d)
        self.denoiser = ActionTokenDenoiser(
            action_dim, cfg.horizon, d, cfg.depth, cfg.heads, cfg.mlp_ratio, cfg.alternate_conditions
        )
        self.init_diffusion()

    @classmethod
    def components(cls, config: RDTConfig) -> dict[str, tuple[str, str, dict]]:
        spec = dict(config.text_encoder)
        return {"text_encoder": ("text_encoder", spec.pop("type"), spec)}

    def init_args(self) -> dict:
        return {**super().init_args(), "text_encoder": self.text_encoder}

    @property
    def uses_goal(self) -> bool:
        return False

    @property
    def uses_instruction(self) -> bool:
        return True

    @property
    def extra_views(self) -> tuple[str, ...]:
        return tuple(self.config.extra_views)

    @property
    def image_size(self) -> int:
        return self.config.image_size

    # ------------------------------------------------------------------ conditioning
    def encode_text(self, instruction: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """B strings -> the frozen encoder's tokens (B, L, Dt) and mask (B, L) (:meth:`TextEncoder.encode`, which
        caches them per instruction).

        Encoded outside inference mode, so a cached embedding made while predicting serves training too."""
        with torch.inference_mode(False), torch.no_grad():
            return self.text_encoder.encode(list(instruction))

    def condition(
        self,
        images: torch.Tensor | None,
        views: torch.Tensor | None,
        state: torch.Tensor,
        instruction: list[str] | None,
        *,
        augment: bool = False,
        generator: torch.Generator | None = None,
    ) -> TokenCondition:
        """(B, To, 3, H, W), (B, To, V, 3, H, W) | None, (B, To, Ds), B strings -> :class:`TokenCondition`.

        ``augment`` crops every frame at a random place (training); otherwise in the centre."""
        cfg, to, nv = self.config, self.config.n_obs_steps, len(self.config.extra_views)
        if images is None or images.ndim != 5 or images.shape[1] != to or images.shape[2] != 3:
            got = None if images is None else tuple(images.shape)
            raise ValueError(f"images must be (B, {to}, 3, H, W), got {got}")
        b = images.shape[0]
        if nv and (views is None or views.ndim != 6 or views.shape[:4] != (b, to, nv, 3)):
            got = None if views is None else tuple(views.shape)
            raise ValueError(
                f"policy '{self.name}' sees extra_views {list(cfg.extra_views)}: views must be "
                f"({b}, {to}, {nv}, 3, H, W), got {got}"
            )
        if state.shape != (b, to, self.state_dim):
            raise ValueError(f"state must be ({b}, {to}, {self.state_dim}), got {tuple(state.shape)}")
        if instruction is None or isinstance(instruction, str) or len(instruction) != b:
            got = "None" if instruction is None else f"{type(instruction).__name__} of length {len(instruction)}"
            raise ValueError(f"policy '{self.name}' reads the instruction: give a list of {b} strings, got {got}")
        crop = lambda x: crop_frames(x, cfg.image_size, cfg.crop_ratio, augment, generator)  # noqa: E731
        frames = crop(images.flatten(0, 1)).unflatten(0, (b, to, 1))  # (B, To, 1, 3, C, C)
        if nv:
            frames = torch.cat([frames, crop(views.flatten(0, 2)).unflatten(0, (b, to, nv))], dim=2)
        fmap = self.obs_encoder.feature_map(frames.flatten(0, 2))  # (B*To*(1+V), 512, h, w)
        h, w = fmap.shape[-2:]
        tokens = self.image_adaptor(fmap.flatten(2).transpose(1, 2))  # (N, h*w, D)
        tokens = tokens.unflatten(0, (b, to, 1 + nv)) + self.view_embed[:, None]  # (B, To, 1+V, h*w, D)
        pos = sincos_3d(to, h, w, cfg.hidden_size, device=tokens.device).view(to, 1, h * w, -1)
        text, mask = self.encode_text(list(instruction))
        text, mask = text.to(tokens.device), mask.to(tokens.device)
        return TokenCondition(
            image=(tokens + pos.to(tokens.dtype)).flatten(1, 3),  # (B, To*(1+V)*h*w, D)
            text=self.text_adaptor(text.to(tokens.dtype)),  # (B, L, D)
            text_mask=mask,
            state=self.state_adaptor(self.state_norm.normalize(state).flatten(1))[:, None],  # (B, 1, D)
        )

    def condition_batch(self, cond: TokenCondition) -> tuple[int, torch.dtype, torch.device]:
        return cond.state.shape[0], cond.state.dtype, cond.state.device

    def denoise_steps(self, cond: TokenCondition, steps: torch.Tensor):
        """``denoise(i, x)`` at DDIM step ``steps[i]``; every block's condition keys and values made once."""
        kv = self.denoiser.context_kv(cond)
        b = cond.state.shape[0]
        return lambda i, x: self.denoiser(x, steps[i].expand(b), cond, kv)

    # ------------------------------------------------------------------ training and inference
    def loss(self, batch: PolicyBatch, *, generator: torch.Generator | None = None) -> torch.Tensor:
        self.check_actions(batch.actions)
        cond = self.condition(
            batch.images, batch.views, batch.state, batch.instruction, augment=self.training, generator=generator
        )
        return self.diffusion_loss(cond, batch.actions, generator)

    @torch.inference_mode()
    def predict(
        self,
        images: torch.Tensor,
        state: torch.Tensor,
        goal: torch.Tensor | None = None,
        *,
        goal_flow: torch.Tensor | None = None,
        points: torch.Tensor | None = None,
        views: torch.Tensor | None = None,
        instruction: list[str] | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """(B, To, 3, H, W), (B, To, Ds), views (B, To, V, 3, H, W), B instructions -> (B, Ta, Da);
        goal, goal_flow and points are ignored. NonFiniteActionError on NaN/inf."""
        cond = self.condition(images, views, state, instruction)
        return self.sample(cond, (images, views, state), generator)
