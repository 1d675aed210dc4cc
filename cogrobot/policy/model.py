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

:class:`ActionDiffusionPolicy` (with :class:`DiffusionHeadConfig`) is the part every diffusion policy
shares: the U-Net, the schedulers, the normalisers, the loss and the DDIM sampling given c; a subclass
builds its encoders and its ``condition`` (``dp3`` in :mod:`cogrobot.policy.dp3`: point clouds). ``rdt-small``
(:mod:`cogrobot.policy.rdt`) keeps the schedulers, the normalisers, the loss and the sampling loop
(:class:`DiffusionConfig`, the head's config without the U-Net) around a transformer denoiser of its own
(:meth:`ActionDiffusionPolicy.denoise_steps`).

With ``goal_flow`` set the policy also sees the planner's predicted flow-video frame at the goal's
index: ``channels`` stacks it beside the goal, (B, 6, S, S) into a goal encoder whose stem takes 6
channels (one pass, pixel-aligned fusion, 9k more parameters); ``encoder`` gives it a ResNet-18 of its
own, whose 512 features join c. The training-data fields (goal_source, goal_cache, real_goal_fraction,
planner_goal_frame, goal_augment, val_fraction) are read by :mod:`cogrobot.policy.data` and
:mod:`cogrobot.policy.train`; the network ignores them.
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import Field, ValidationInfo, field_validator
from torch.nn import functional as F

from cogrobot.core import ComponentConfig, GoalPolicy, PolicyBatch
from cogrobot.policy.encoders import FEATURE_DIM, ResNet18Encoder
from cogrobot.policy.normalize import MinMaxNormalizer, fit_action_state
from cogrobot.policy.unet import TemporalUnet1d


class NonFiniteActionError(RuntimeError):
    """``predict`` produced NaN or infinite actions; the eval loop ends the episode as failed and counts it."""


def check_finite(name: str, actions: torch.Tensor, inputs: tuple[torch.Tensor | None, ...]) -> torch.Tensor:
    """``actions`` if all finite, else :class:`NonFiniteActionError` saying whether ``inputs`` (the tensors the
    chunk was predicted from) were already non-finite."""
    if torch.isfinite(actions).all():
        return actions
    bad = (~torch.isfinite(actions)).sum().item()
    inputs_ok = all(bool(torch.isfinite(x).all()) for x in inputs if x is not None)
    raise NonFiniteActionError(
        f"policy '{name}' predicted {bad} non-finite action values "
        f"({'inputs finite' if inputs_ok else 'inputs already contain NaN/inf'})"
    )


def check_goal(name: str, goal: torch.Tensor | None, b: int) -> None:
    """A one-line error unless ``goal`` is a (b, 3, H, W) goal image batch for policy ``name``."""
    if goal is None:
        raise ValueError(f"policy '{name}' needs a goal image (B, 3, H, W), got None")
    if goal.ndim != 4 or goal.shape[:2] != (b, 3):
        raise ValueError(f"goal must be ({b}, 3, H, W), got {tuple(goal.shape)}")


class PolicyConfig(ComponentConfig):
    """What ``cogrobot train policy`` reads from every policy's config (:mod:`cogrobot.policy.train`)."""

    val_fraction: float = Field(
        0.0,
        ge=0,
        lt=1,
        description="Training: fraction of the episode files held out (split by name with data.seed, as "
        "'cogrobot data prepare' splits) and scored by open-loop action error every train.eval_every steps; "
        "the normalisers are fitted on the rest. 0 = train on every episode.",
    )


class DiffusionConfig(PolicyConfig):
    """What every action-diffusion policy shares, whatever its denoiser: history, chunk, noise schedule."""

    n_obs_steps: int = Field(2, ge=1, description="To: observation frames and joint states in the history.")
    horizon: int = Field(16, ge=1, description="Ta: actions in a predicted chunk, the first for the current step.")
    n_action_steps: int = Field(
        8,
        ge=1,
        validate_default=True,
        description="Actions of each chunk executed before replanning (receding horizon).",
    )
    train_timesteps: int = Field(100, ge=2, description="Number of DDPM noise levels used in training.")
    inference_steps: int = Field(10, ge=1, description="DDIM denoising steps per predicted chunk.")
    beta_schedule: Literal["squaredcos_cap_v2", "linear", "scaled_linear"] = Field(
        "squaredcos_cap_v2", description="diffusers beta schedule of the noise levels."
    )
    prediction_type: Literal["epsilon", "sample"] = Field(
        "epsilon", description="What the denoiser predicts: the noise ('epsilon') or the clean chunk ('sample')."
    )
    clip_sample: bool = Field(True, description="Clip the denoised normalised chunk to [-1, 1] at every step.")

    @field_validator("n_action_steps")
    @classmethod
    def _fits_chunk(cls, v: int, info: ValidationInfo) -> int:
        horizon = info.data.get("horizon")
        if horizon is not None and v > horizon:
            raise ValueError(f"n_action_steps ({v}) cannot exceed horizon ({horizon})")
        return v


class DiffusionHeadConfig(DiffusionConfig):
    """The action-diffusion head of the U-Net policies: history, chunk, noise schedule, and the 1-D U-Net."""

    down_dims: list[int] = Field(
        [64, 128],
        min_length=1,
        validate_default=True,
        description="U-Net width per level; each level but the "
        "last halves the chunk, so horizon must be divisible by 2**(len(down_dims)-1).",
    )
    step_embed_dim: int = Field(64, ge=2, description="Width of the diffusion-step embedding.")
    kernel_size: int = Field(5, ge=1, description="Temporal convolution kernel of the U-Net (odd).")
    groups: int = Field(
        8,
        ge=1,
        validate_default=True,
        description="GroupNorm groups in the U-Net; must divide every width in down_dims.",
    )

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


class DiffusionPolicyConfig(DiffusionHeadConfig):
    """Config of the goal-free baseline: the head and a ResNet-18 over the frames; the goal-conditioned policy adds
    its goal encoder's fields."""

    image_size: int = Field(
        64, ge=16, description="Side of the square frames the encoders see; other sizes are resized."
    )
    encoder_norm: Literal["group", "batch"] = Field(
        "group",
        description="Norm layers of the ResNet-18 encoders: 'group' replaces BatchNorm by GroupNorm, 'batch' keeps it.",
    )
    obs_encoder_weights: str | None = Field(
        None,
        description="Local safetensors file of torchvision resnet18 "
        "weights for the observation encoder; null = random init. Never downloaded.",
    )
    crop_ratio: float = Field(
        0.9,
        gt=0,
        le=1,
        description="Augmentation: the encoders see a crop of side round(ratio * image_size), at a random place "
        "per frame in training and in the centre at inference (Diffusion Policy's random crop); 1 = no crop.",
    )


class GoalConfig(PolicyConfig):
    """The goal fields every goal-conditioned policy shares (``goal-diffusion``, ``goal-act``): which frames train as
    goals (read by :mod:`cogrobot.policy.data`, :class:`cogrobot.policy.data.GoalSource`) and the goal encoder's
    weights, and whether the goal comes with the plan's flow frame (``goal_flow``; a policy that cannot see it
    narrows the field to 'none')."""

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
    goal_flow: Literal["none", "channels", "encoder"] = Field(
        "none",
        description="Also see the plan's predicted flow-video frame at the goal's index: 'channels' stacks it "
        "beside the goal as 3 more input channels of the goal encoder, 'encoder' gives it a ResNet-18 of its own "
        "(512 more condition features); 'none' = goal image only. Needs goal_cache (training) and a planner with "
        "a text-to-flow model (control).",
    )
    goal_source: Literal["real", "planner"] = Field(
        "real",
        description="Training goals: 'real' = the episode's own frame t+n; 'planner' = a frame the planner "
        "predicted on the training episode (goal_cache): of the latest plan made at or before t, the frame "
        "closest to t+n (or frame planner_goal_frame).",
    )
    goal_cache: str | None = Field(
        None,
        validate_default=True,
        description="Training: goal cache folder from 'cogrobot policy goals' (the planner's predictions on the "
        "training episodes); needed by goal_source 'planner' and by goal_flow.",
    )
    real_goal_fraction: float = Field(
        0.0,
        ge=0,
        le=1,
        description="With goal_source 'planner': fraction of training samples that get the real frame t+n instead "
        "(drawn per sample and epoch).",
    )
    planner_goal_frame: int | None = Field(
        None,
        description="With goal_source 'planner': always this frame index of the latest plan (negative counts from "
        "the end; as 'cogrobot eval --goal-frame'); null = the frame closest to t+n.",
    )
    goal_augment: float = Field(
        0.0,
        ge=0,
        le=1,
        description="Training: strength of random goal-image augmentation (shift up to 8%, Gaussian blur up to "
        "sigma 1.5 px, brightness/contrast/saturation +-20%, pixel noise up to std 0.05, all at strength 1); "
        "0 = none.",
    )

    @field_validator("goal_cache")
    @classmethod
    def _cache_when_needed(cls, v: str | None, info: ValidationInfo) -> str | None:
        source, flow = info.data.get("goal_source"), info.data.get("goal_flow")
        if v is None and (source == "planner" or flow not in (None, "none")):
            need = "goal_source 'planner'" if source == "planner" else f"goal_flow '{flow}'"
            raise ValueError(f"{need} needs goal_cache (a folder from 'cogrobot policy goals')")
        return v


class GoalDiffusionConfig(DiffusionPolicyConfig, GoalConfig):
    """Config of the goal-conditioned diffusion policy: the baseline's fields and the goal fields."""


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


class ActionDiffusionPolicy(GoalPolicy):
    """The shared model base: a condition vector c (B, Dc) from a subclass's :meth:`condition`, and the FiLM
    1-D U-Net that denoises normalised action chunks given c (training loss, DDIM sampling), with the
    action/state normalisers. A subclass builds its encoders, then calls :meth:`init_head` with its Dc."""

    _interface = True
    #: From this many ``predict`` calls on, the denoiser runs through a TorchScript trace (the same kernels,
    #: about half the time of an eager step at batch 1 on a CPU; tracing costs about a second, once); None: never.
    trace_denoiser_after: int | None = 2

    def init_head(self, cond_dim: int) -> None:
        """The denoiser for a condition of ``cond_dim`` features, the normalisers and the noise schedulers."""
        cfg = self.config
        self.cond_dim = cond_dim
        self.denoiser = TemporalUnet1d(
            self.action_dim, cond_dim, tuple(cfg.down_dims), cfg.step_embed_dim, cfg.kernel_size, cfg.groups
        )
        self.init_diffusion()

    def init_diffusion(self) -> None:
        """The normalisers and the noise schedulers (:meth:`init_head` calls it; a policy with a denoiser of its
        own builds ``self.denoiser``, then calls this and overrides :meth:`denoise_steps`)."""
        try:
            from diffusers import DDIMScheduler, DDPMScheduler
        except ImportError as exc:  # pragma: no cover - diffusers is a core dependency
            raise ImportError("the diffusion policies need diffusers: pip install 'diffusers>=0.30'") from exc
        cfg = self.config
        self.action_norm = MinMaxNormalizer(self.action_dim)
        self.state_norm = MinMaxNormalizer(self.state_dim)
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
    def obs_steps(self) -> int:
        return self.config.n_obs_steps

    @property
    def action_steps(self) -> int:
        return self.config.horizon

    def set_normalizer(self, stats: dict[str, torch.Tensor]) -> None:
        fit_action_state(self.action_norm, self.state_norm, stats)

    def check_actions(self, actions: torch.Tensor) -> None:
        if actions.ndim != 3 or actions.shape[1:] != (self.config.horizon, self.action_dim):
            raise ValueError(
                f"actions must be (B, {self.config.horizon}, {self.action_dim}), got {tuple(actions.shape)}"
            )

    def diffusion_loss(
        self, cond: torch.Tensor, actions: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """c (B, Dc), raw actions (B, Ta, Da) -> the denoising loss of a noised chunk at a random level."""
        clean = self.action_norm.normalize(actions)  # (B, Ta, Da) in [-1, 1]
        rng_device = clean.device if generator is None else generator.device  # a CPU generator may drive CUDA data
        noise = torch.randn(clean.shape, generator=generator, device=rng_device, dtype=clean.dtype).to(clean.device)
        steps = torch.randint(0, self.config.train_timesteps, (clean.shape[0],), generator=generator, device=rng_device)
        steps = steps.to(clean.device)
        noisy = self.train_scheduler.add_noise(clean, noise, steps)
        pred = self.denoiser(noisy, steps, cond)
        target = noise if self.config.prediction_type == "epsilon" else clean
        return F.mse_loss(pred, target)

    def sample(
        self, cond: torch.Tensor, inputs: tuple[torch.Tensor, ...], generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """c (B, Dc) -> (B, Ta, Da) raw actions by DDIM from Gaussian noise; NonFiniteActionError on NaN/inf
        (saying whether ``inputs``, the tensors c was made from, were already non-finite)."""
        b, dtype, device = self.condition_batch(cond)
        x = torch.randn(
            (b, self.config.horizon, self.action_dim),
            generator=generator,
            dtype=dtype,
            device="cpu" if generator is None else generator.device,
        ).to(device)
        sched = self.sample_scheduler
        sched.set_timesteps(self.config.inference_steps, device=device)
        steps = sched.timesteps
        self._chunks += 1
        denoise = self.denoise_steps(cond, steps)
        for i, t in enumerate(steps):
            x = sched.step(denoise(i, x), t, x, generator=generator).prev_sample
        return check_finite(self.name, self.action_norm.unnormalize(x), inputs)

    def condition_batch(self, cond) -> tuple[int, torch.dtype, torch.device]:
        """The batch size, dtype and device of a condition made by :meth:`condition` (here c (B, Dc))."""
        return cond.shape[0], cond.dtype, cond.device

    def denoise_steps(self, cond, steps: torch.Tensor):
        """``denoise(i, x)``: the denoiser's output at DDIM step ``steps[i]`` for the noisy chunk x (B, Ta, Da).

        The U-Net's FiLM parameters depend on (t, c) only: those of every step are made at once, in one batch
        of len(steps) * B rows; from the ``trace_denoiser_after``-th chunk on the U-Net runs traced.
        """
        b = cond.shape[0]
        mods = self.denoiser.modulations(steps.repeat_interleave(b), cond.repeat(len(steps), 1))
        trace = self.trace_denoiser_after is not None and self._chunks > self.trace_denoiser_after
        net = self.denoiser.traced_denoise if trace else self.denoiser.denoise

        def denoise(i: int, x: torch.Tensor) -> torch.Tensor:
            rows = slice(i * b, (i + 1) * b)
            return net(x, [(gain[rows], shift[rows]) for gain, shift in mods])

        return denoise


def resize_square(images: torch.Tensor, size: int) -> torch.Tensor:
    """(N, K, H, W) -> (N, K, S, S), S = ``size`` (bilinear with antialiasing; as is when already S): how every
    image policy brings a frame of another size to its ``image_size``."""
    if images.shape[-2:] != (size, size):
        images = F.interpolate(images, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return images


def crop_frames(
    images: torch.Tensor, size: int, crop_ratio: float, augment: bool = False, generator=None
) -> torch.Tensor:
    """(N, K, H, W) -> (N, K, C, C): resized to S = ``size`` if needed (:func:`resize_square`), then cropped to
    C = round(crop_ratio * S): at a random place per image with ``augment`` (training), else in the centre. The
    K channels of an image (a goal with its flow frame stacked beside it) share one crop."""
    images = resize_square(images, size)
    c = max(1, round(crop_ratio * size))
    if c == size:
        return images
    if not augment:
        lo = (size - c) // 2
        return images[..., lo : lo + c, lo : lo + c]
    n = images.shape[0]
    gen_device = "cpu" if generator is None else generator.device
    rows, cols = torch.randint(0, size - c + 1, (2, n), generator=generator, device=gen_device).tolist()
    return torch.stack([img[:, r : r + c, q : q + c] for img, r, q in zip(images, rows, cols)])


class GoalDiffusionPolicy(ActionDiffusionPolicy):
    """Goal-conditioned diffusion policy: two ResNet-18 encoders (history, goal) + FiLM 1-D U-Net denoiser."""

    name = "goal-diffusion"
    Config = GoalDiffusionConfig
    test_params = TINY
    with_goal = True

    def __init__(self, config=None, *, action_dim: int = 14, state_dim: int = 14):
        super().__init__(config, action_dim=action_dim, state_dim=state_dim)
        cfg = self.config
        self.obs_encoder = ResNet18Encoder(cfg.encoder_norm, cfg.obs_encoder_weights, "obs_encoder_weights")
        flow = getattr(cfg, "goal_flow", "none") if self.with_goal else "none"
        self.goal_encoder = (
            ResNet18Encoder(
                cfg.encoder_norm, cfg.goal_encoder_weights, "goal_encoder_weights", 6 if flow == "channels" else 3
            )
            if self.with_goal
            else None
        )
        self.flow_encoder = ResNet18Encoder(cfg.encoder_norm) if flow == "encoder" else None
        goal_feats = (FEATURE_DIM if self.with_goal else 0) + (FEATURE_DIM if self.flow_encoder is not None else 0)
        self.init_head(cfg.n_obs_steps * (FEATURE_DIM + state_dim) + goal_feats)

    @property
    def uses_goal(self) -> bool:
        return self.with_goal

    @property
    def uses_goal_flow(self) -> bool:
        return self.with_goal and self.config.goal_flow != "none"

    @property
    def image_size(self) -> int:
        return self.config.image_size

    # ------------------------------------------------------------------ conditioning
    def _resized(self, images: torch.Tensor) -> torch.Tensor:
        """(N, K, H, W) -> (N, K, S, S), S = image_size (:func:`resize_square`)."""
        return resize_square(images, self.config.image_size)

    def _frames(self, images: torch.Tensor, augment: bool = False, generator=None) -> torch.Tensor:
        """(N, K, H, W) -> (N, K, C, C): resized to S = image_size if needed, then cropped to C = crop_ratio * S.

        The crop is random per frame with ``augment`` (the training loss), else central (inference); the
        K channels of a frame (a goal with its flow frame stacked beside it) share one crop (:func:`crop_frames`).
        """
        return crop_frames(images, self.config.image_size, self.config.crop_ratio, augment, generator)

    def condition(
        self,
        images: torch.Tensor,
        state: torch.Tensor,
        goal: torch.Tensor | None,
        *,
        goal_flow: torch.Tensor | None = None,
        augment: bool = False,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """(B, To, 3, H, W), (B, To, Ds), (B, 3, H, W) | None [, goal_flow (B, 3, H, W)] -> c (B, Dc).

        ``augment`` crops the frames at random places (training); otherwise in the centre. ``goal_flow``
        (the predicted flow-video frame at the goal's index) is read when ``uses_goal_flow``.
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
            check_goal(self.name, goal, b)
            mode = self.config.goal_flow
            if mode != "none" and (goal_flow is None or goal_flow.shape[:2] != (b, 3) or goal_flow.ndim != 4):
                got = None if goal_flow is None else tuple(goal_flow.shape)
                raise ValueError(f"policy '{self.name}' (goal_flow '{mode}') needs goal_flow ({b}, 3, H, W), got {got}")
            if mode == "channels":  # the flow frame as 3 more channels of the goal: (B, 6, S, S), one crop for both
                goal = torch.cat([self._resized(goal), self._resized(goal_flow)], dim=1)
            parts.append(self.goal_encoder(self._frames(goal, augment, generator)))  # + (B, 512)
            if mode == "encoder":
                parts.append(self.flow_encoder(self._frames(goal_flow, augment, generator)))  # + (B, 512)
        return torch.cat(parts, dim=-1)

    # ------------------------------------------------------------------ training
    def loss(self, batch: PolicyBatch, *, generator: torch.Generator | None = None) -> torch.Tensor:
        self.check_actions(batch.actions)
        goal = batch.goal if self.with_goal else None
        flow = batch.goal_flow if self.uses_goal_flow else None
        cond = self.condition(
            batch.images, batch.state, goal, goal_flow=flow, augment=self.training, generator=generator
        )
        return self.diffusion_loss(cond, batch.actions, generator)

    # ------------------------------------------------------------------ inference
    @torch.inference_mode()
    def predict(
        self,
        images: torch.Tensor,
        state: torch.Tensor,
        goal: torch.Tensor | None = None,
        *,
        goal_flow: torch.Tensor | None = None,
        points: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """(B, To, 3, H, W), (B, To, Ds), goal [, goal_flow] -> (B, Ta, Da); raises NonFiniteActionError on NaN/inf.

        ``points`` is ignored (these policies see images)."""
        if not self.uses_goal_flow:
            goal_flow = None
        if not self.with_goal:
            goal = None
        cond = self.condition(images, state, goal, goal_flow=goal_flow)
        return self.sample(cond, (images, state), generator)


class DiffusionPolicy(GoalDiffusionPolicy):
    """The Diffusion Policy baseline: the same network without the goal encoder; the goal is ignored."""

    name = "diffusion-policy"
    Config = DiffusionPolicyConfig
    with_goal = False
