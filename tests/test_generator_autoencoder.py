"""The causal video autoencoder of dit-small: compression, causality, training, freezing, sharing one copy."""

import json

import pytest
import torch
from safetensors.torch import load_file

from cogrobot.core import VideoBatch
from cogrobot.core.errors import ConfigError, DataError
from cogrobot.models.autoencoder import (
    FORMAT,
    CausalTemporalConv,
    CausalVideoAutoencoder,
    TimeDown,
    TimeUp,
    depth_to_space,
    space_to_depth,
)
from cogrobot.registry import get_registry


def _video(b=1, f=17, s=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, f, 3, s, s, generator=g) * 2 - 1


@pytest.mark.parametrize("frames", [9, 2, 1])
def test_temporal_conv_is_a_kt_x_1_x_1_conv3d_front_padded_with_frame_zero(frames):
    conv = CausalTemporalConv(5, 7)
    x = torch.randn(2, frames, 4, 6, 5)  # (B, F, H, W, C)
    xc = x.permute(0, 4, 1, 2, 3)  # (B, C, F, H, W)
    padded = torch.cat([xc[:, :, :1].expand(-1, -1, 2, -1, -1), xc], dim=2)
    weight = conv.weight.view(7, 3, 5).transpose(1, 2)[..., None, None]  # (Co, Ci, kt, 1, 1), taps oldest first
    ref = torch.nn.functional.conv3d(padded, weight, conv.bias).permute(0, 2, 3, 4, 1)
    torch.testing.assert_close(conv(x), ref, atol=1e-5, rtol=1e-5)


def test_space_to_depth_is_pixel_unshuffle_and_depth_to_space_inverts_it():
    x = torch.randn(2, 3, 5, 8, 8)  # (B, F, C, H, W)
    s2d = space_to_depth(x.permute(0, 1, 3, 4, 2))  # (B, F, 4, 4, 4C)
    ref = torch.nn.functional.pixel_unshuffle(x.flatten(0, 1), 2).unflatten(0, (2, 3))
    torch.testing.assert_close(s2d.permute(0, 1, 4, 2, 3), ref)
    torch.testing.assert_close(depth_to_space(s2d), x)


def test_temporal_resampling_starts_as_the_pair_mean_and_a_repeat():
    x = torch.randn(2, 9, 4, 4, 6)  # (B, 1 + 2n, H, W, C)
    down = TimeDown(6)(x)
    assert down.shape == (2, 5, 4, 4, 6)
    torch.testing.assert_close(down[:, 0], x[:, 0])  # frame 0 alone
    torch.testing.assert_close(down[:, 1:], 0.5 * (x[:, 1::2] + x[:, 2::2]))
    up = TimeUp(6)(down)
    assert up.shape == x.shape
    torch.testing.assert_close(up[:, 0], down[:, 0])
    torch.testing.assert_close(up[:, 1::2], down[:, 1:])
    torch.testing.assert_close(up[:, 2::2], down[:, 1:])


@pytest.mark.parametrize(("compression", "side"), [(4, 8), (8, 4)])
def test_compresses_17_frames_to_5_and_back(compression, side):
    ae = CausalVideoAutoencoder(latent_channels=4, channels=8, spatial_compression=compression).eval()
    with torch.no_grad():
        z = ae.encode(_video(2, 17, 32))
        assert z.shape == (2, 4, 5, side, side)
        assert ae.decode(z).shape == (2, 17, 3, 32, 32)
    with pytest.raises(ValueError, match="1 \\+ 4k"):
        ae.encode(_video(1, 16, 32))


@pytest.mark.parametrize("compression", [4, 8])
def test_latent_frame_k_depends_on_pixel_frames_up_to_4k_only(compression):
    ae = CausalVideoAutoencoder(latent_channels=4, channels=8, spatial_compression=compression).eval()
    video = _video(1, 17, 16).requires_grad_()
    mean, logvar = ae.posterior(video)
    for k in range(5):
        (grad,) = torch.autograd.grad(mean[:, :, k].sum() + logvar[:, :, k].sum(), video, retain_graph=True)
        seen = grad.abs().flatten(2).sum(-1)[0]  # (F,): how much each pixel frame moves latent frame k
        assert (seen[4 * k + 1 :] == 0).all(), (k, seen)  # structurally zero, not just small
        assert (seen[max(4 * k - 3, 0) : 4 * k + 1] > 0).all(), (k, seen)  # the frames it encodes


@pytest.mark.parametrize("compression", [4, 8])
def test_decoded_frame_j_depends_on_latent_frames_up_to_ceil_j_over_4_only(compression):
    ae = CausalVideoAutoencoder(latent_channels=4, channels=8, spatial_compression=compression).eval()
    side = 16 // compression
    z = torch.randn(1, 4, 5, side, side, requires_grad=True)
    video = ae.decode(z)
    assert video.shape == (1, 17, 3, 16, 16)
    for j in range(17):
        (grad,) = torch.autograd.grad(video[:, j].sum(), z, retain_graph=True)
        seen = grad.abs().sum((0, 1, 3, 4))  # (F',)
        last = -(-j // 4)
        assert (seen[last + 1 :] == 0).all(), (j, seen)
        assert seen[last] > 0, (j, seen)


def test_latent_frame_0_of_the_inp_condition_is_exactly_frame_0s():
    """The generators' first-frame condition: [frame0, -1, -1, ...] has frame 0's own latent frame 0."""
    ae = CausalVideoAutoencoder(latent_channels=4, channels=8).eval()
    video = _video(2)
    blank = torch.cat([video[:, :1], -torch.ones_like(video[:, 1:])], dim=1)
    with torch.no_grad():
        a, b = ae.encode(video), ae.encode(blank)
    torch.testing.assert_close(a[:, :, 0], b[:, :, 0], rtol=0, atol=0)
    assert (a[:, :, 1:] - b[:, :, 1:]).abs().max() > 1e-3


def _smooth_video(b=2, f=5, s=16):
    """Moving sinusoid patterns: compressible, unlike uniform noise."""
    y, x = torch.meshgrid(torch.linspace(0, 3.14, s), torch.linspace(0, 3.14, s), indexing="ij")
    t = torch.arange(f)[:, None, None, None] * 0.3
    phase = torch.arange(b)[:, None, None, None, None] * 1.0
    c = torch.arange(3)[:, None, None]
    return torch.sin(x + t + c + phase) * torch.cos(y - t + phase)  # (B, F, 3, S, S)


def test_training_lowers_the_loss_and_sets_the_latent_scale():
    torch.manual_seed(0)
    ae = CausalVideoAutoencoder(latent_channels=4, channels=8).train()
    v = _smooth_video()
    opt = torch.optim.Adam(ae.parameters(), lr=3e-3)
    first = None
    for _ in range(20):
        loss = ae(v)  # forward == loss, for DDP
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.6 * first, (first, loss.item())
    assert int(ae.latent_std_steps) == 20
    ae.eval()
    with torch.no_grad():
        std = ae.encode(v).std().item()
    assert 0.5 < std < 2.0, std  # scaled latents are about unit variance


def _gen(**params):
    cls = get_registry().get("generator", "dit-small")
    return cls({**cls.test_params, **params}, text_dim=8)


def test_generator_keeps_its_autoencoder_frozen():
    gen = _gen().train()
    assert not any(p.requires_grad for p in gen.autoencoder.parameters())
    assert not gen.autoencoder.training
    ids = {id(p) for p in gen.autoencoder.parameters()}
    assert ids.isdisjoint(id(p) for p in gen.trainable_parameters())
    v = _video(2, 5, 16)
    gen.loss(VideoBatch(v[:, 0], v, torch.randn(2, 3, 8), torch.ones(2, 3, dtype=torch.bool))).backward()
    assert all(p.grad is None for p in gen.autoencoder.parameters())
    gen.freeze_autoencoder(False)  # what `cogrobot train autoencoder` does
    assert all(p.requires_grad for p in gen.autoencoder.parameters()) and gen.autoencoder.training


def test_one_trained_autoencoder_serves_both_generators(tmp_path):
    a = _gen()
    a.freeze_autoencoder(False)
    a.autoencoder.loss(_video(1, 5, 16)).backward()  # one step moves the latent scale
    a.freeze_autoencoder()
    path = a.save_autoencoder(tmp_path / "ae.safetensors")
    b = _gen(autoencoder_path=str(path))
    v = _video(1, 5, 16)
    torch.testing.assert_close(a.encode(v), b.encode(v))
    assert not any(p.requires_grad for p in b.autoencoder.parameters())
    with pytest.raises(DataError, match="does not fit"):
        _gen(latent_channels=3, autoencoder_path=str(path))
    with pytest.raises(ConfigError, match="autoencoder_path"):
        _gen(autoencoder_path=str(tmp_path / "missing.safetensors"))


def test_builtin_autoencoder_paths_resolve_inside_the_package_and_unknown_names_list_the_shipped_ones():
    from pathlib import Path

    from cogrobot.weights import builtin_weights, resolve_weights_path

    assert resolve_weights_path("some/dir/ae.safetensors") == Path("some/dir/ae.safetensors")  # a path stays one
    with pytest.raises(ConfigError) as err:
        _gen(autoencoder_path="builtin:no-such-weights")
    msg = str(err.value)
    assert "field 'autoencoder_path'" in msg and "unknown built-in weights 'builtin:no-such-weights'" in msg
    assert all(f"builtin:{n}" in msg for n in builtin_weights()) and "\n" not in msg


def test_the_shipped_autoencoder_loads_frozen_and_checked_into_the_default_generator():
    """builtin:dit-small-ae-aloha-64 (the embedded default's; docs/training.md): its generator loads it frozen."""
    from cogrobot.config import load_config
    from cogrobot.weights import builtin_weights, read_weights, resolve_weights_path

    assert "dit-small-ae-aloha-64" in builtin_weights()
    path = resolve_weights_path("builtin:dit-small-ae-aloha-64")
    assert (path.parent / "provenance.json").is_file()  # how it was trained: command, commit, data, steps
    params = load_config(None).generator.params
    assert params["autoencoder_path"] == "builtin:dit-small-ae-aloha-64"
    gen = get_registry().get("generator", "dit-small")(params, text_dim=384)
    shipped = read_weights(path)
    assert all(torch.equal(gen.autoencoder.state_dict()[k], v) for k, v in shipped.items())
    assert not any(p.requires_grad for p in gen.autoencoder.parameters())


def _old_format(state: dict, prefix: str = "") -> dict:
    """Saved weights as an autoencoder of format 1 wrote them (no format_version tensor)."""
    return {k: v for k, v in state.items() if k != f"{prefix}format_version"}


def test_weights_of_an_older_format_fail_with_one_line_saying_so(tmp_path):
    from safetensors.torch import save_file

    from cogrobot import checkpoint

    a = _gen()
    assert CausalVideoAutoencoder.format_error(a.autoencoder.state_dict()) is None
    old = tmp_path / "old.safetensors"
    save_file(_old_format(a.autoencoder.state_dict()), str(old))
    with pytest.raises(DataError, match=f"format 1 and this cogrobot builds format {FORMAT}") as err:
        _gen(autoencoder_path=str(old))
    assert str(err.value).startswith(f"{old}: ") and "\n" not in str(err.value)
    assert "cogrobot train autoencoder" in str(err.value)
    # a whole generator saved with one (an old run's train/<task>/model)
    folder = checkpoint.save(a, tmp_path / "gen")
    state = load_file(str(folder / "model.safetensors"))
    save_file(_old_format(state, "autoencoder."), str(folder / "model.safetensors"))
    desc = json.loads((folder / "config.json").read_text())
    del desc["weights"]  # an old run's config.json has no digest
    (folder / "config.json").write_text(json.dumps(desc))
    with pytest.raises(DataError, match=f"format 1 and this cogrobot builds format {FORMAT}") as err:
        checkpoint.load(folder, get_registry())
    assert str(err.value).startswith(str(folder / "model.safetensors")) and "\n" not in str(err.value)


def test_the_autoencoder_format_keys_the_autoencoder_stage(monkeypatch):
    """A new weight format retrains the autoencoder in ``cogrobot run`` instead of reusing an old cache entry."""
    from cogrobot.assembler import Assembler
    from cogrobot.config import load_config
    from cogrobot.experiment.stages import _autoencoder_fingerprint
    from cogrobot.models import dit_small

    cls = get_registry().get("generator", "dit-small")
    assert cls.autoencoder_config(cls.test_params)["autoencoder_format"] == FORMAT
    assembler = Assembler(load_config(None, {"generator": "dit-small"}), get_registry())
    now = _autoencoder_fingerprint(assembler)
    monkeypatch.setattr(dit_small, "AUTOENCODER_FORMAT", FORMAT + 1)
    assert _autoencoder_fingerprint(assembler) != now
