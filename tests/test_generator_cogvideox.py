"""The cogvideox adapter: zero-initialised widening keeps the pretrained model, local loading, LoRA, errors."""

import copy

import pytest
import torch

from cogrobot.assembler import build_generator
from cogrobot.config import ComponentSpec
from cogrobot.core import VideoBatch
from cogrobot.core.errors import ConfigError
from cogrobot.models.cogvideox import TINY_TRANSFORMER, TINY_VAE, widen_patch_embed
from cogrobot.registry import get_registry

REG = get_registry()
C = TINY_VAE["latent_channels"]


def tiny_transformer(in_channels: int = 2 * C + 1):
    from diffusers import CogVideoXTransformer3DModel

    torch.manual_seed(0)
    cfg = {**TINY_TRANSFORMER, "in_channels": in_channels}
    return CogVideoXTransformer3DModel(**cfg, sample_frames=9, sample_height=4, sample_width=4).eval()


def run(model, x, text, t=torch.tensor([400])):
    with torch.no_grad():
        return model(hidden_states=x, encoder_hidden_states=text, timestep=t, return_dict=False)[0]


@pytest.mark.parametrize("pretrained_in", [2 * C + 1, C])  # an InP checkpoint, a plain text-to-video one
def test_widening_keeps_the_pretrained_output(pretrained_in):
    old = tiny_transformer(pretrained_in)
    new = copy.deepcopy(old)
    added = C  # a concat conditioner
    widen_patch_embed(new, C, added, C + added + 1 + C)
    assert new.patch_embed.proj.in_channels == new.config.in_channels == 3 * C + 1
    g = torch.Generator().manual_seed(0)
    x_old = torch.randn(1, 3, pretrained_in, 4, 4, generator=g)  # (B, F', C_in, h, w), diffusers' layout
    text = torch.randn(1, TINY_TRANSFORMER["max_text_seq_length"], TINY_TRANSFORMER["text_embed_dim"], generator=g)
    noisy, rest = x_old[:, :, :C], x_old[:, :, C:]
    missing = 2 * C + 1 - pretrained_in
    flow, extra = torch.randn(1, 3, added, 4, 4, generator=g), torch.randn(1, 3, missing, 4, 4, generator=g)
    x_new = torch.cat([noisy, flow, rest, extra], dim=2)
    torch.testing.assert_close(run(new, x_new, text), run(old, x_old, text))


def build(cond_name="concat", **params):
    """cogvideox at its test sizes with ``params`` changed, wired to ``cond_name`` as the assembler wires it."""
    spec = ComponentSpec(type="cogvideox", params={**REG.get("generator", "cogvideox").test_params, **params})
    return build_generator(REG, spec, ComponentSpec(type=cond_name), TINY_TRANSFORMER["text_embed_dim"], seed=0)


def test_flow_has_no_effect_at_step_zero():
    gen = build("concat").eval()
    c, f, h, w = gen.latent_shape
    g = torch.Generator().manual_seed(0)
    noisy, fa, fb = torch.randn(3, 1, c, f, h, w, generator=g)
    inpaint = gen.first_frame_condition(torch.zeros(1, 3, *gen.video_shape[1:]))
    text, mask = torch.randn(1, 3, 32, generator=g), torch.ones(1, 3, dtype=torch.bool)
    with torch.no_grad():
        a = gen.denoise(gen._model_input(noisy, fa, inpaint), torch.tensor([300]), text, mask, None)
        b = gen.denoise(gen._model_input(noisy, fb, inpaint), torch.tensor([300]), text, mask, None)
    torch.testing.assert_close(a, b)
    assert inpaint[:, 0, 0].max() == pytest.approx(gen.vae.config.scaling_factor)  # the Fun InP mask value


def test_loads_a_local_fun_layout(tmp_path):
    from diffusers import AutoencoderKLCogVideoX

    tr = tiny_transformer()
    tr.save_pretrained(tmp_path / "transformer")
    torch.manual_seed(1)
    vae = AutoencoderKLCogVideoX(**TINY_VAE)
    vae.save_pretrained(tmp_path / "vae")
    gen = build("none", tiny_random=False, model_dir=str(tmp_path))
    cls = REG.get("generator", "cogvideox")
    assert cls.conditioner_dims(gen.config) == (C, 16)
    torch.testing.assert_close(gen.transformer.patch_embed.proj.weight, tr.patch_embed.proj.weight)
    torch.testing.assert_close(gen.text_proj.weight, tr.patch_embed.text_proj.weight)  # moved, not re-initialised
    torch.testing.assert_close(gen.vae.encoder.conv_in.conv.weight, vae.encoder.conv_in.conv.weight)


def test_lora_trains_adapters_and_patch_embedding_only():
    gen = build("concat", training="lora", lora_rank=4, lora_alpha=4.0).train()
    names = {n for n, p in gen.named_parameters() if p.requires_grad}
    assert any("lora_A" in n for n in names) and "transformer.patch_embed.proj.weight" in names
    assert all("lora" in n or n.startswith(("transformer.patch_embed.proj", "conditioner")) for n in names), names
    frozen = {n: p.detach().clone() for n, p in gen.named_parameters() if not p.requires_grad}
    f, h, w = gen.video_shape
    v = torch.rand(2, f, 3, h, w) * 2 - 1
    batch = VideoBatch(v[:, 0], v, torch.randn(2, 3, 32), torch.ones(2, 3, dtype=torch.bool), v)
    opt = torch.optim.AdamW(gen.trainable_parameters(), lr=1e-2)
    for _ in range(2):
        opt.zero_grad()
        gen.loss(batch).backward()
        opt.step()
    assert all(torch.equal(p, frozen[n]) for n, p in gen.named_parameters() if n in frozen)


def test_missing_weights_are_one_line_errors(tmp_path):
    for params, needle in [
        ({"tiny_random": False}, "model_dir"),
        ({"tiny_random": False, "model_dir": str(tmp_path)}, "config.json is missing"),
        ({"frames": 13}, "1 + 8k"),
    ]:
        with pytest.raises(ConfigError) as err:
            build("none", **params)
        assert needle in str(err.value) and "\n" not in str(err.value)


def test_context_is_padded_to_the_checkpoint_length():
    gen = build("cross-attention")
    tokens = torch.randn(2, 5, 16)
    ctx = gen._context(torch.randn(2, 3, 32), torch.ones(2, 3, dtype=torch.bool), tokens)
    assert ctx.shape == (2, TINY_TRANSFORMER["max_text_seq_length"], 16)
    torch.testing.assert_close(ctx[:, 3:8], tokens)
    with pytest.raises(ValueError, match="no room"):
        gen._context(torch.randn(2, 3, 32), torch.ones(2, 3, dtype=torch.bool), torch.randn(2, 16, 16))
