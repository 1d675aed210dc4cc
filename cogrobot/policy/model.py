"""The goal-conditioned diffusion policy (CogRobot's controller) and its goal-free baseline (Diffusion Policy).

pi(a_t:t+Ta | o_t-To+1:t, o_goal): a ResNet-18 encodes each history frame, a second ResNet-18 the
goal frame; their features and the normalised joint states are concatenated into one condition
vector c that FiLM-conditions a 1-D temporal U-Net (:mod:`cogrobot.policy.unet`), which denoises a
normalised action chunk. Training noises chunks with diffusers' ``DDPMScheduler``; inference runs
``DDIMScheduler`` for ``inference_steps`` steps (10 by default) from Gaussian noise.

Shapes (B batch, To = n_obs_steps, Ta = horizon, Da/Ds action/state size, S = image_size):
    images (B, To, 3, H, W) in [0, 1]   state (B, To, Ds)   goal (B, 3, H, W) in [0, 1] or None
    c = [obs features (B, To*512) | state (B, To*Ds) | goal features (B, 512)]
    actions (B, Ta, Da) in raw units; the first action is for the last observed step.

``diffusion-policy`` is the same class with ``uses_goal`` False: no goal encoder, no goal features
in c, and the goal argument ignored.
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field, ValidationInfo, field_validator
from torch.nn import functional as F

from cogrobot.core import ComponentConfig, GoalPolicy, PolicyBatch
from cogrobot.policy.encoders import FEATURE_DIM, ResNet18Encoder
from cogrobot.policy.normalize import MinMaxNormalizer
from cogrobot.policy.unet import TemporalUnet1d


class NonFiniteActionError(RuntimeError):
    """``predict`` produced NaN or infinite actions; the eval loop ends the episode as failed and counts it."""


class DiffusionPolicyConfig(ComponentConfig):
    """Config of the goal-free baseline; the goal-conditioned policy adds its goal encoder's fields."""

    image_size: int = Field(
        64, ge=16, description="Side of the square frames the encoders see; other sizes are resized."
    )
    n_obs_steps: int = Field(2, ge=1, description="To: observation frames and joint states in the history.")
    horizon: int = Field(16, ge=1, description="Ta: actions in a predicted chunk, the first for the current step.")
    n_action_steps: int = Field(
        8, ge=1, description="Actions of each chunk executed before replanning (receding horizon)."
    )
    down_dims: list[int] = Field(
        [64, 128],
        min_length=1,
        description="U-Net width per level; each level but the "
        "last halves the chunk, so horizon must be divisible by 2**(len(down_dims)-1).",
    )
    step_embed_dim: int = Field(64, ge=2, description="Width of the diffusion-step embedding.")
    kernel_size: int = Field(5, ge=1, description="Temporal convolution kernel of the U-Net (odd).")
    groups: int = Field(8, ge=1, description="GroupNorm groups in the U-Net; must divide every width in down_dims.")
    encoder_norm: Literal["group", "batch"] = Field(
        "group",
        description="Norm layers of the ResNet-18 encoders: 'group' replaces BatchNorm by GroupNorm, 'batch' keeps it.",
    )
    obs_encoder_weights: str | None = Field(
        None,
        description="Local safetensors file of torchvision resnet18 "
        "weights for the observation encoder; null = random init. Never downloaded.",
    )
    train_timesteps: int = Field(100, ge=2, description="Number of DDPM noise levels used in training.")
    inference_steps: int = Field(10, ge=1, description="DDIM denoising steps per predicted chunk.")
    beta_schedule: Literal["squaredcos_cap_v2", "linear", "scaled_linear"] = Field(
        "squaredcos_cap_v2", description="diffusers beta schedule of the noise levels."
    )
    prediction_type: Literal["epsilon", "sample"] = Field(
        "epsilon", description="What the U-Net predicts: the noise ('epsilon') or the clean chunk ('sample')."
    )
    clip_sample: bool = Field(True, description="Clip the denoised normalised chunk to [-1, 1] at every step.")
    crop_ratio: float = Field(
        0.9,
        gt=0,
        le=1,
        description="Augmentation: the encoders see a crop of side round(ratio * image_size), at a random place "
        "per frame in training and in the centre at inference (Diffusion Policy's random crop); 1 = no crop.",
    )

    @field_validator("n_action_steps")
    @classmethod
    def _fits_chunk(cls, v: int, info: ValidationInfo) -> int:
        horizon = info.data.get("horizon")
        if horizon is not None and v > horizon:
            raise ValueError(f"n_action_steps ({v}) cannot exceed horizon ({horizon})")
        return v

    @field_validator("down_dims")
    @classmethod
    def _divides_horizon(cls, v: list[int], info: ValidationInfo) -> list[int]:
        horizon, factor = info.data.get("horizon"), 2 ** (len(v) - 1)
        if horizon is not None and horizon % factor:
            raise ValueError(f"horizon ({horizon}) must be divisible by 2**(len(down_dims)-1) = {factor}")
        return v

    @field_validator("kernel_size")
    @classmethod
    def _odd(cls, v: int) -> int:
        if v % 2 == 0:
            raise ValueError(f"kernel_size must be odd, got {v}")
        return v

    @field_validator("groups")
    @classmethod
    def _divides_widths(cls, v: int, info: ValidationInfo) -> int:
        bad = [d for d in info.data.get("down_dims") or [] if d % v]
        if bad:
            raise ValueError(f"groups ({v}) must divide every width in down_dims; it does not divide {bad}")
        return v


class GoalDiffusionConfig(DiffusionPolicyConfig):
    goal_encoder_weights: str | None = Field(
        None,
        description="Local safetensors file of torchvision resnet18 "
        "weights for the goal encoder; null = random init. Never downloaded.",
    )
    goal_horizon: int = Field(
        32,
        ge=1,
        description="n_max: training goals are frame t+n, n ~ U{1..n_max}, of the same episode. The default is "
        "a 17-frame predicted clip at frame interval 2 (16 x 2 steps); a planner should pick goals this far ahead.",
    )


#: Small network for tests and contract tests (16x16 frames, two-level U-Net, 2 DDIM steps).
TINY = {
    "image_size": 16,
    "horizon": 8,
    "n_action_steps": 4,
    "down_dims": [16, 32],
    "step_embed_dim": 16,
    "kernel_size": 3,
    "train_timesteps": 20,
    "inference_steps": 2,
}


class GoalDiffusionPolicy(GoalPolicy):
    """Goal-conditioned diffusion policy: two ResNet-18 encoders (history, goal) + FiLM 1-D U-Net denoiser."""

    name = "goal-diffusion"
    Config = GoalDiffusionConfig
    test_params = TINY
    with_goal = True
    #: From this many ``predict`` calls on, the denoiser runs through a TorchScript trace (the same kernels,
    #: about half the time of an eager step at batch 1 on a CPU; tracing costs about a second, once); None: never.
    trace_denoiser_after: int | None = 2

    def __init__(self, config=None, *, action_dim: int = 14, state_dim: int = 14):
        super().__init__(config, action_dim=action_dim, state_dim=state_dim)
        try:
            from diffusers import DDIMScheduler, DDPMScheduler
        except ImportError as exc:  # pragma: no cover - diffusers is a core dependency
            raise ImportError("the diffusion policies need diffusers: pip install 'diffusers>=0.30'") from exc
        cfg = self.config
        self.obs_encoder = ResNet18Encoder(cfg.encoder_norm, cfg.obs_encoder_weights, "obs_encoder_weights")
        self.goal_encoder = (
            ResNet18Encoder(cfg.encoder_norm, cfg.goal_encoder_weights, "goal_encoder_weights")
            if self.with_goal
            else None
        )
        self.cond_dim = cfg.n_obs_steps * (FEATURE_DIM + state_dim) + (FEATURE_DIM if self.with_goal else 0)
        self.denoiser = TemporalUnet1d(
            action_dim, self.cond_dim, tuple(cfg.down_dims), cfg.step_embed_dim, cfg.kernel_size, cfg.groups
        )
        self.action_norm = MinMaxNormalizer(action_dim)
        self.state_norm = MinMaxNormalizer(state_dim)
        sched = dict(
            num_train_timesteps=cfg.train_timesteps,
            beta_schedule=cfg.beta_schedule,
            prediction_type=cfg.prediction_type,
            clip_sample=cfg.clip_sample,
        )
        self.train_scheduler = DDPMScheduler(**sched)
        self.sample_scheduler = DDIMScheduler(**sched)
        self._chunks = 0  # predict calls so far (see trace_denoiser_after)

    @property
    def uses_goal(self) -> bool:
        return self.with_goal

    @property
    def obs_steps(self) -> int:
        return self.config.n_obs_steps

    @property
    def action_steps(self) -> int:
        return self.config.horizon

    @property
    def image_size(self) -> int:
        return self.config.image_size

    def set_normalizer(self, stats: dict[str, torch.Tensor]) -> None:
        missing = {"action_min", "action_max", "state_min", "state_max"} - stats.keys()
        if missing:
            raise ValueError(f"set_normalizer needs {sorted(missing)}")
        self.action_norm.fit(stats["action_min"], stats["action_max"])
        self.state_norm.fit(stats["state_min"], stats["state_max"])

    # ------------------------------------------------------------------ conditioning
    def _frames(self, images: torch.Tensor, augment: bool = False, generator=None) -> torch.Tensor:
        """(N, 3, H, W) -> (N, 3, C, C): resized to S = image_size if needed, then cropped to C = crop_ratio * S.

        The crop is random per frame with ``augment`` (the training loss), else central (inference).
        """
        s = self.config.image_size
        if images.shape[-2:] != (s, s):
            images = F.interpolate(images, size=(s, s), mode="bilinear", antialias=True, align_corners=False)
        c = max(1, round(self.config.crop_ratio * s))
        if c == s:
            return images
        if not augment:
            lo = (s - c) // 2
            return images[..., lo : lo + c, lo : lo + c]
        n = images.shape[0]
        gen_device = "cpu" if generator is None else generator.device
        rows, cols = torch.randint(0, s - c + 1, (2, n), generator=generator, device=gen_device).tolist()
        return torch.stack([img[:, r : r + c, q : q + c] for img, r, q in zip(images, rows, cols)])

    def condition(
        self,
        images: torch.Tensor,
        state: torch.Tensor,
        goal: torch.Tensor | None,
        *,
        augment: bool = False,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """(B, To, 3, H, W), (B, To, Ds), (B, 3, H, W) | None -> condition vector c (B, Dc).

        ``augment`` crops the frames at random places (training); otherwise in the centre.
        """
        to = self.config.n_obs_steps
        if images.ndim != 5 or images.shape[1] != to or images.shape[2] != 3:
            raise ValueError(f"images must be (B, {to}, 3, H, W), got {tuple(images.shape)}")
        if state.shape != (*images.shape[:2], self.state_dim):
            raise ValueError(f"state must be (B, {to}, {self.state_dim}), got {tuple(state.shape)}")
        b = images.shape[0]
        feats = self.obs_encoder(self._frames(images.flatten(0, 1), augment, generator)).view(b, -1)  # (B, To*512)
        parts = [feats, self.state_norm.normalize(state).flatten(1)]  # + (B, To*Ds)
        if self.with_goal:
            if goal is None:
                raise ValueError(f"policy '{self.name}' needs a goal image (B, 3, H, W), got None")
            if goal.ndim != 4 or goal.shape[0] != b or goal.shape[1] != 3:
                raise ValueError(f"goal must be ({b}, 3, H, W), got {tuple(goal.shape)}")
            parts.append(self.goal_encoder(self._frames(goal, augment, generator)))  # + (B, 512)
        return torch.cat(parts, dim=-1)

    # ------------------------------------------------------------------ training
    def loss(self, batch: PolicyBatch, *, generator: torch.Generator | None = None) -> torch.Tensor:
        actions = batch.actions
        if actions.ndim != 3 or actions.shape[1:] != (self.config.horizon, self.action_dim):
            raise ValueError(
                f"actions must be (B, {self.config.horizon}, {self.action_dim}), got {tuple(actions.shape)}"
            )
        goal = batch.goal if self.with_goal else None
        cond = self.condition(batch.images, batch.state, goal, augment=self.training, generator=generator)
        clean = self.action_norm.normalize(actions)  # (B, Ta, Da) in [-1, 1]
        rng_device = clean.device if generator is None else generator.device  # a CPU generator may drive CUDA data
        noise = torch.randn(clean.shape, generator=generator, device=rng_device, dtype=clean.dtype).to(clean.device)
        steps = torch.randint(0, self.config.train_timesteps, (clean.shape[0],), generator=generator, device=rng_device)
        steps = steps.to(clean.device)
        noisy = self.train_scheduler.add_noise(clean, noise, steps)
        pred = self.denoiser(noisy, steps, cond)
        target = noise if self.config.prediction_type == "epsilon" else clean
        return F.mse_loss(pred, target)

    # ------------------------------------------------------------------ inference
    @torch.inference_mode()
    def predict(
        self,
        images: torch.Tensor,
        state: torch.Tensor,
        goal: torch.Tensor | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """(B, To, 3, H, W), (B, To, Ds), goal -> (B, Ta, Da); raises :class:`NonFiniteActionError` on NaN/inf."""
        cond = self.condition(images, state, goal if self.with_goal else None)
        b = cond.shape[0]
        x = torch.randn(
            (b, self.config.horizon, self.action_dim),
            generator=generator,
            dtype=cond.dtype,
            device="cpu" if generator is None else generator.device,
        ).to(cond.device)
        sched = self.sample_scheduler
        sched.set_timesteps(self.config.inference_steps, device=cond.device)
        steps = sched.timesteps
        # The FiLM parameters depend on (t, c) only: those of every step, in one batch of len(steps) * B rows.
        mods = self.denoiser.modulations(steps.repeat_interleave(b), cond.repeat(len(steps), 1))
        self._chunks += 1
        trace = self.trace_denoiser_after is not None and self._chunks > self.trace_denoiser_after
        denoise = self.denoiser.traced_denoise if trace else self.denoiser.denoise
        for i, t in enumerate(steps):
            rows = slice(i * b, (i + 1) * b)
            eps = denoise(x, [(gain[rows], shift[rows]) for gain, shift in mods])
            x = sched.step(eps, t, x, generator=generator).prev_sample
        actions = self.action_norm.unnormalize(x)
        if not torch.isfinite(actions).all():
            bad = (~torch.isfinite(actions)).sum().item()
            inputs_ok = bool(torch.isfinite(images).all() and torch.isfinite(state).all())
            raise NonFiniteActionError(
                f"policy '{self.name}' predicted {bad} non-finite action values "
                f"({'inputs finite' if inputs_ok else 'inputs already contain NaN/inf'})"
            )
        return actions


class DiffusionPolicy(GoalDiffusionPolicy):
    """The Diffusion Policy baseline: the same network without the goal encoder; the goal is ignored."""

    name = "diffusion-policy"
    Config = DiffusionPolicyConfig
    with_goal = False
