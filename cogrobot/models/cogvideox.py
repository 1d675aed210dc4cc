"""``cogvideox``: an adapter over diffusers' CogVideoXTransformer3DModel + AutoencoderKLCogVideoX.

It loads a local weights directory laid out like CogVideoX-Fun-V1.1-2b-InP (``transformer/`` and
``vae/`` subfolders in diffusers format; nothing is downloaded) and trains it through the same
:class:`~cogrobot.models.latent_diffusion.LatentDiffusionGenerator` code as ``dit-small``:

- input channels are [noisy latent C | conditioner's added channels | mask 1 | first-frame latent C],
  the CogVideoX-Fun InP layout with the conditioner's channels inserted after the noisy latent. The
  patch embedding is widened with zero weights for every channel the checkpoint lacks (the
  conditioner's, and the InP ones for a plain text-to-video checkpoint), so at step 0 the
  pretrained model computes exactly what it did before;
- the text projection moves out of the patch embedding, so conditioner tokens (already at the
  transformer width) can join the projected text; text + tokens are padded to the checkpoint's
  ``max_text_seq_length`` (its position embedding expects that length). A text encoder of another
  width than the checkpoint's (T5-XXL: 4096) gets a new, trained projection;
- ``training: full`` trains the transformer; ``lora`` adds peft LoRA adapters on to_q/to_k/to_v and
  trains those plus the (widened) patch embedding; the VAE is always frozen.

``tiny_random`` builds a tiny random transformer and VAE instead of loading weights (CPU tests).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import torch
from pydantic import Field
from torch import nn

from cogrobot.core.errors import ConfigError, PluginError
from cogrobot.models.latent_diffusion import DiffusionConfig, LatentDiffusionGenerator

#: The tiny random model of ``tiny_random`` (tests): 4 latent channels, 4x spatial compression.
TINY_VAE = dict(
    block_out_channels=(8, 8, 8),
    latent_channels=4,
    layers_per_block=1,
    norm_num_groups=2,
    temporal_compression_ratio=4,
    down_block_types=("CogVideoXDownBlock3D",) * 3,
    up_block_types=("CogVideoXUpBlock3D",) * 3,
)
TINY_TRANSFORMER = dict(
    num_attention_heads=2,
    attention_head_dim=8,
    in_channels=9,
    out_channels=4,
    time_embed_dim=8,
    text_embed_dim=32,
    num_layers=1,
    patch_size=2,
    max_text_seq_length=16,
    temporal_compression_ratio=4,
)


def _diffusers():
    try:
        import diffusers
    except ImportError:  # pragma: no cover - diffusers is a core dependency here
        raise PluginError("generator 'cogvideox' needs diffusers: pip install diffusers") from None
    return diffusers


def _read_config(model_dir: str, sub: str) -> dict:
    path = Path(model_dir) / sub / "config.json"
    if not path.is_file():
        raise ConfigError(
            f"generator 'cogvideox': field 'model_dir': {path} is missing (expected a "
            f"CogVideoX-Fun-V1.1-2b-InP layout with transformer/ and vae/)"
        )
    return json.loads(path.read_text())


def widen_patch_embed(transformer: nn.Module, latent_channels: int, added: int, want: int) -> None:
    """Give ``transformer.patch_embed.proj`` ``want`` input channels, zero weights on the new ones.

    Old layout [noisy C | rest]; new layout [noisy C | added | rest | missing InP channels], where the
    zero columns are the ``added`` conditioner channels and any InP channels the checkpoint lacks.
    """
    old = transformer.patch_embed.proj
    if not isinstance(old, nn.Conv2d):
        raise ConfigError(
            "generator 'cogvideox': only CogVideoX 1.0-style patch embeddings (patch_size_t empty) can be widened"
        )
    have = old.in_channels
    if have == want:
        return
    c = latent_channels
    new = nn.Conv2d(want, old.out_channels, old.kernel_size, old.stride, bias=old.bias is not None)
    new.to(device=old.weight.device, dtype=old.weight.dtype)
    with torch.no_grad():
        new.weight.zero_()
        new.weight[:, :c] = old.weight[:, :c]
        new.weight[:, c + added : c + added + have - c] = old.weight[:, c:]
        if old.bias is not None:
            new.bias.copy_(old.bias)
    transformer.patch_embed.proj = new
    transformer.register_to_config(in_channels=want)


class CogVideoX(LatentDiffusionGenerator):
    """CogVideoX(-Fun InP) transformer and 3D VAE from a local directory, adapted to cogrobot's conditioners."""

    name = "cogvideox"
    autoencoder_trainable = False
    test_params = {
        "tiny_random": True,
        "frames": 9,
        "height": 8,
        "width": 8,
        "prediction_type": "epsilon",
        "snr_shift_scale": 1.0,
        "rescale_betas_zero_snr": False,
    }

    class Config(DiffusionConfig):
        model_dir: str | None = Field(
            None,
            description=(
                "Local CogVideoX weights in diffusers layout with transformer/ and vae/ subfolders, e.g. "
                "CogVideoX-Fun-V1.1-2b-InP. Required unless tiny_random."
            ),
        )
        tiny_random: bool = Field(
            False,
            description=(
                "Tests only: build a tiny randomly initialised transformer and VAE instead of loading model_dir."
            ),
        )
        frames: int = Field(17, ge=1, description="Frames per clip; 1 + 8k (17 -> 5 latent frames, 49 -> 13).")
        height: int = Field(256, ge=8, description="Frame height in pixels (divisible by 8 x patch size = 16).")
        width: int = Field(256, ge=8, description="Frame width in pixels (divisible by 8 x patch size = 16).")
        training: Literal["full", "lora"] = Field(
            "lora",
            description=(
                "full: train every transformer weight; lora: peft LoRA on to_q/to_k/to_v plus the patch embedding."
            ),
        )
        lora_rank: int = Field(64, ge=1, description="LoRA rank r.")
        lora_alpha: float = Field(64.0, gt=0, description="LoRA alpha (the update is scaled by alpha / r).")
        dtype: Literal["float32", "bfloat16", "float16"] = Field(
            "float32", description=("Dtype of the transformer and VAE weights (bfloat16 on a GPU halves memory).")
        )
        gradient_checkpointing: bool = Field(False, description="Recompute blocks in backward (less memory).")
        prediction_type: Literal["epsilon", "v_prediction"] = Field(
            "v_prediction", description="Training target; CogVideoX was trained with v_prediction."
        )
        snr_shift_scale: float = Field(3.0, gt=0, description="SNR shift of the schedule (CogVideoX: 3.0).")
        rescale_betas_zero_snr: bool = Field(True, description="Zero terminal SNR, as CogVideoX's scheduler.")

    def __init__(self, config=None, *, conditioner=None, text_dim: int = 4096):
        super().__init__(config, conditioner=conditioner, text_dim=text_dim)
        cfg = self.config
        d = _diffusers()
        dtype = getattr(torch, cfg.dtype)
        if cfg.tiny_random:
            s = 2 ** (len(TINY_VAE["block_out_channels"]) - 1)
            self.vae = d.AutoencoderKLCogVideoX(**TINY_VAE, sample_height=cfg.height, sample_width=cfg.width)
            self.transformer = d.CogVideoXTransformer3DModel(
                **TINY_TRANSFORMER, sample_frames=cfg.frames, sample_height=cfg.height // s, sample_width=cfg.width // s
            )
        elif not cfg.model_dir:
            raise ConfigError(
                "generator 'cogvideox': field 'model_dir' is not set; give a local CogVideoX weights "
                "directory (transformer/ and vae/, e.g. CogVideoX-Fun-V1.1-2b-InP) or set tiny_random"
            )
        else:
            _read_config(cfg.model_dir, "transformer"), _read_config(cfg.model_dir, "vae")
            self.vae = d.AutoencoderKLCogVideoX.from_pretrained(cfg.model_dir, subfolder="vae", torch_dtype=dtype)
            self.transformer = d.CogVideoXTransformer3DModel.from_pretrained(
                cfg.model_dir, subfolder="transformer", torch_dtype=dtype
            )
        if cfg.tiny_random and dtype != torch.float32:
            self.vae.to(dtype)
            self.transformer.to(dtype)
        tcfg, c = self.transformer.config, self.vae.config.latent_channels
        if tcfg.patch_size_t is not None:
            raise ConfigError("generator 'cogvideox': CogVideoX 1.5 checkpoints (patch_size_t) are not supported")
        f, h, w = self.video_shape
        s, p = self.spatial_compression, tcfg.patch_size
        if (f - 1) % 8 or h % (s * p) or w % (s * p):  # the VAE decodes an odd number of latent frames to 1 + 4k
            raise ConfigError(
                f"generator 'cogvideox': frames must be 1 + 8k (9, 17, 49) and height/width divisible "
                f"by {s * p}, got {f}x{h}x{w}"
            )
        added = conditioner.added_channels if conditioner is not None else 0
        if tcfg.in_channels not in (c, 2 * c + 1):
            raise ConfigError(
                f"generator 'cogvideox': transformer in_channels {tcfg.in_channels} is neither {c} "
                f"(text-to-video) nor {2 * c + 1} (InP)"
            )
        widen_patch_embed(self.transformer, c, added, c + added + 1 + c)
        # text projection outside the patch embedding, so conditioner tokens can join the projected text
        old = self.transformer.patch_embed.text_proj
        self.text_proj = old if text_dim == old.in_features else nn.Linear(text_dim, old.out_features).to(dtype)
        self.transformer.patch_embed.text_proj = nn.Identity()
        self.max_text = tcfg.max_text_seq_length
        if cfg.gradient_checkpointing:
            self.transformer.enable_gradient_checkpointing()
        if cfg.training == "lora":
            from peft import LoraConfig

            self.transformer.requires_grad_(False)
            self.transformer.add_adapter(
                LoraConfig(
                    r=cfg.lora_rank,
                    lora_alpha=cfg.lora_alpha,
                    init_lora_weights=True,
                    target_modules=["to_q", "to_k", "to_v"],
                )
            )
            self.transformer.patch_embed.proj.requires_grad_(True)
            if self.text_proj is old:  # the pretrained projection stays frozen too
                self.text_proj.requires_grad_(False)
        self.freeze_autoencoder()

    @property
    def autoencoder(self) -> nn.Module:
        """The frozen CogVideoX VAE (a property, so its weights appear once in the state dict)."""
        return self.vae

    # ------------------------------------------------------------------ sizes
    @classmethod
    def conditioner_dims(cls, config) -> tuple[int, int]:
        config = cls.parse_config(config)
        if config.tiny_random:
            vae, tr = TINY_VAE, TINY_TRANSFORMER
        elif config.model_dir:
            vae, tr = _read_config(config.model_dir, "vae"), _read_config(config.model_dir, "transformer")
        else:
            raise ConfigError("generator 'cogvideox': field 'model_dir' is not set (needed to size the conditioner)")
        return vae.get("latent_channels", 16), tr.get("num_attention_heads", 30) * tr.get("attention_head_dim", 64)

    @property
    def spatial_compression(self) -> int:
        return 2 ** (len(self.vae.config.block_out_channels) - 1)

    @property
    def video_shape(self) -> tuple[int, int, int]:
        return self.config.frames, self.config.height, self.config.width

    @property
    def latent_shape(self) -> tuple[int, int, int, int]:
        f, h, w = self.video_shape
        s = self.spatial_compression
        return self.vae.config.latent_channels, (f - 1) // 4 + 1, h // s, w // s

    @property
    def first_frame_mask_value(self) -> float:
        return float(self.vae.config.scaling_factor)

    # ------------------------------------------------------------------ autoencoder and denoiser
    def encode(self, video: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            x = video.transpose(1, 2).to(self.vae.dtype)  # (B, 3, F, H, W)
            return self.vae.encode(x).latent_dist.mode().float() * self.vae.config.scaling_factor

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            z = (latent / self.vae.config.scaling_factor).to(self.vae.dtype)
            return self.vae.decode(z).sample.transpose(1, 2).float()  # (B, F, 3, H, W)

    def load_autoencoder(self, path) -> None:
        raise ConfigError(
            f"generator 'cogvideox' comes with its pretrained VAE (field 'model_dir'); it does not load {path}"
        )

    def _context(self, text: torch.Tensor, text_mask: torch.Tensor, tokens: torch.Tensor | None) -> torch.Tensor:
        """(B, L, Dt), (B, L), (B, N, D) -> (B, max_text_seq_length, D): projected text, then tokens, then padding."""
        n_tok = 0 if tokens is None else tokens.shape[1]
        room = self.max_text - n_tok
        if room < 1:
            raise ValueError(f"{n_tok} conditioner tokens leave no room for text in {self.max_text} context slots")
        dtype = self.text_proj.weight.dtype
        text = (text * text_mask[..., None].to(text.dtype))[:, :room].to(dtype)
        text = torch.nn.functional.pad(text, (0, 0, 0, room - text.shape[1]))  # zero text = T5 padding zeroed
        txt = self.text_proj(text)  # (B, room, D)
        if tokens is None:
            return txt
        return torch.cat([txt[:, : text_mask.shape[1]], tokens.to(dtype), txt[:, text_mask.shape[1] :]], dim=1)

    def _rotary(self, latent_frames: int, h: int, w: int, device):
        tcfg = self.transformer.config
        if not tcfg.use_rotary_positional_embeddings:
            return None
        from diffusers.models.embeddings import get_3d_rotary_pos_embed
        from diffusers.pipelines.cogvideo.pipeline_cogvideox import get_resize_crop_region_for_grid

        p = tcfg.patch_size
        crops = get_resize_crop_region_for_grid((h // p, w // p), tcfg.sample_width // p, tcfg.sample_height // p)
        grid = (h // p, w // p)
        return get_3d_rotary_pos_embed(
            embed_dim=tcfg.attention_head_dim,
            crops_coords=crops,
            grid_size=grid,
            temporal_size=latent_frames,
            device=device,
        )

    def denoise(self, x, t, text, text_mask, tokens):
        _, _, f, h, w = x.shape
        ctx = self._context(text, text_mask, tokens)
        out = self.transformer(
            hidden_states=x.transpose(1, 2).to(ctx.dtype),
            encoder_hidden_states=ctx,
            timestep=t,
            image_rotary_emb=self._rotary(f, h, w, x.device),
            return_dict=False,
        )[0]
        return out.transpose(1, 2).float()  # (B, C, F', h, w)
