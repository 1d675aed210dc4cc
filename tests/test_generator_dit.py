"""dit-small and the shared latent-diffusion base: sizes, InP first frame, text masking, schedules, learning."""

import pytest
import torch

from cogrobot.core import VideoBatch
from cogrobot.core.errors import ConfigError
from cogrobot.models.dit import VideoDiT
from cogrobot.registry import get_registry

REG = get_registry()


def gen(**params):
    cls = REG.get("generator", "dit-small")
    return cls({**cls.test_params, **params}, text_dim=8)


def test_default_size_is_17_frames_64px_to_5_latent_frames():
    cls = REG.get("generator", "dit-small")
    cfg = cls.parse_config({})
    assert cls.conditioner_dims(cfg) == (4, 256)
    g = cls(cfg, text_dim=384)
    assert g.video_shape == (17, 64, 64) and g.latent_shape == (4, 5, 16, 16)
    assert g.dit.pos.shape == (1, 5 * 8 * 8, 256)  # 320 tokens of 2x2 latent patches


def test_size_fields_override_the_preset():
    cls = REG.get("generator", "dit-small")
    assert cls.conditioner_dims(cls.parse_config({"size": "tiny", "hidden_size": 48})) == (4, 48)
    g = gen(hidden_size=48, depth=3, heads=4)
    assert len(g.dit.blocks) == 3 and g.dit.blocks[0].heads == 4 and g.dit.x_embed.out_features == 48


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"frames": 16}, "frames"),
        ({"height": 18}, "height"),
        ({"size": "huge"}, "size"),
        ({"depth": 0}, "depth"),
        ({"rescale_betas_zero_snr": True}, "rescale_betas_zero_snr"),
    ],
)
def test_bad_config_is_one_line(params, field):
    with pytest.raises(ConfigError) as err:
        gen(**params)
    assert "\n" not in str(err.value) and "dit-small" in str(err.value) and field in str(err.value)


def test_first_frame_enters_the_inp_way():
    g = gen().eval()
    f, h, w = g.video_shape
    video = torch.rand(2, f, 3, h, w) * 2 - 1
    inpaint = g.first_frame_condition(video[:, 0])  # (B, 1 + C, F', h, w)
    mask, latent = inpaint[:, :1], inpaint[:, 1:]
    assert torch.equal(mask[:, :, 0], torch.ones_like(mask[:, :, 0])) and mask[:, :, 1:].abs().max() == 0
    # the causal autoencoder: latent frame 0 of [frame0, -1, ...] is the latent of the clip's frame 0
    torch.testing.assert_close(latent[:, :, 0], g.encode(video)[:, :, 0])


def test_first_frame_pixels_add_the_frame_space_to_depth_on_every_latent_frame():
    from cogrobot.train.latents import cache_key

    off, on = gen().eval(), gen(first_frame_pixels=True).eval()
    on.autoencoder.load_state_dict(off.autoencoder.state_dict())
    f, h, w = on.video_shape
    s = on.config.spatial_compression
    frame = torch.rand(2, 3, h, w) * 2 - 1
    cond = on.first_frame_condition(frame)
    base = off.first_frame_condition(frame)
    assert cond.shape == (2, base.shape[1] + 3 * s * s, *base.shape[2:])
    torch.testing.assert_close(cond[:, : base.shape[1]], base)  # the InP part is unchanged
    for k in range(cond.shape[2]):  # the frame itself, s x s blocks stacked on channels, on each latent frame
        torch.testing.assert_close(cond[:, base.shape[1] :, k], torch.nn.functional.pixel_unshuffle(frame, s))
    assert on.dit.in_channels == off.dit.in_channels + 3 * s * s
    # one pixel of the frame changes the condition (a latent can blur it away; the pixels cannot)
    poked = frame.clone()
    poked[0, 1, 5, 7] += 0.5
    assert not torch.equal(on.first_frame_condition(poked), cond)
    # the latent cache keeps the two kinds of first-frame latents apart, though the autoencoder is the same
    assert cache_key(on, "h", "train") != cache_key(off, "h", "train")
    v = frame[:, None].expand(-1, f, -1, -1, -1)
    batch = VideoBatch(frame, v.contiguous(), torch.randn(2, 3, 8), torch.ones(2, 3, dtype=torch.bool))
    assert torch.isfinite(on.train().loss(batch))
    out = on.eval().sample(frame, batch.text, batch.text_mask, steps=2, generator=torch.Generator().manual_seed(0))
    assert out.shape == (2, f, 3, h, w)


def _perturb(module, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.2)


def test_padded_text_tokens_are_ignored_and_real_ones_matter():
    dit = VideoDiT(5, 2, (2, 4, 4), text_dim=8, hidden_size=32, depth=2, heads=2)
    _perturb(dit)  # leave the zero init so the output depends on the input
    x, t = torch.randn(1, 5, 2, 4, 4), torch.tensor([100])
    text, mask = torch.randn(1, 4, 8), torch.tensor([[True, True, False, False]])
    out = dit(x, t, text, mask)
    other = text.clone()
    other[:, 2:] = torch.randn(1, 2, 8)
    torch.testing.assert_close(dit(x, t, other, mask), out)
    other[:, 0] += 1.0
    assert (dit(x, t, other, mask) - out).abs().max() > 1e-4


def test_zero_init_predicts_zero_and_the_schedule_matches_diffusers():
    from diffusers import DDPMScheduler

    g = gen()
    x = torch.randn(1, *g.latent_shape)
    inpaint = g.first_frame_condition(torch.zeros(1, 3, 16, 16))
    assert (
        g.denoise(
            g._model_input(x, None, inpaint),
            torch.tensor([3]),
            torch.randn(1, 2, 8),
            torch.ones(1, 2, dtype=torch.bool),
            None,
        )
        .abs()
        .max()
        == 0
    )  # adaLN-Zero + zero final layer
    ref = DDPMScheduler(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012)
    torch.testing.assert_close(g.train_scheduler.alphas_cumprod, ref.alphas_cumprod)
    ddim = g.sample_scheduler(10)
    assert len(ddim.timesteps) == 10 and int(ddim.timesteps[0]) == 999  # trailing spacing starts at pure noise


def test_v_prediction_and_snr_shift_change_the_target_and_schedule():
    g = gen(prediction_type="v_prediction", snr_shift_scale=3.0)
    base = gen()
    a, b = g.train_scheduler.alphas_cumprod, base.train_scheduler.alphas_cumprod
    torch.testing.assert_close(a, b / (3.0 - 2.0 * b))
    z, n, t = torch.randn(2, 4, 2, 4, 4), torch.randn(2, 4, 2, 4, 4), torch.tensor([10, 900])
    v = g._target(z, n, t)
    s = a[t].sqrt().view(-1, 1, 1, 1, 1)
    torch.testing.assert_close(v, s * n - (1 - s**2).sqrt() * z)


def test_a_few_steps_fit_a_fixed_batch():
    torch.manual_seed(0)
    g = gen(hidden_size=32).train()
    f, h, w = g.video_shape
    v = torch.rand(2, f, 3, h, w, generator=torch.Generator().manual_seed(0)) * 2 - 1
    batch = VideoBatch(v[:, 0], v, torch.randn(2, 3, 8), torch.ones(2, 3, dtype=torch.bool))

    def fixed_loss():
        torch.manual_seed(123)  # same noise and timesteps every time
        with torch.no_grad():
            return g.loss(batch).item()

    before = fixed_loss()
    opt = torch.optim.Adam(g.trainable_parameters(), lr=1e-2)
    for _ in range(10):
        torch.manual_seed(123)
        loss = g.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert fixed_loss() < 0.6 * before
