"""LPIPS/FVD plumbing with randomly initialised backbones saved to temp files.

These networks are untrained: the tests check shapes, loading, conversion and the unavailable
notice, and that our LPIPS computes what the reference `lpips` package computes for the same
backbone. No number from them is ever reported.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from cogrobot.config.evaluation import EvalConfig
from cogrobot.core.errors import ConfigError
from cogrobot.eval.convert import convert
from cogrobot.eval.evaluate import VideoEvaluator
from cogrobot.eval.fvd import fvd_from_features, i3d_features, load_i3d
from cogrobot.eval.i3d import InceptionI3d
from cogrobot.eval.perceptual import LPIPSAlex, load_lpips, lpips_per_clip
from cogrobot.eval.weights import Unavailable


@pytest.fixture(scope="module")
def alex_file(tmp_path_factory):
    from torchvision.models import alexnet

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "alexnet_random.safetensors"
    save_file({k: v.contiguous() for k, v in alexnet(weights=None).state_dict().items()}, str(path))
    return path


@pytest.fixture(scope="module")
def i3d_file(tmp_path_factory):
    torch.manual_seed(0)
    net = InceptionI3d()
    path = tmp_path_factory.mktemp("w") / "i3d_random.safetensors"
    state = {k: v for k, v in net.state_dict().items() if not k.endswith("num_batches_tracked")}
    save_file(state, str(path))
    return path


def test_missing_weights_are_unavailable(tmp_path):
    for found in (load_lpips(None), load_lpips(tmp_path / "nope.safetensors"), load_i3d(tmp_path / "nope.safetensors")):
        assert isinstance(found, Unavailable) and ("not found" in found.reason or "configured" in found.reason)


def test_wrong_weights_file_is_a_config_error(tmp_path, alex_file):
    with pytest.raises(ConfigError, match="Conv3d_1a_7x7"):
        load_i3d(alex_file)
    with pytest.raises(ConfigError, match="not a .safetensors"):
        load_lpips(tmp_path / "x.pth") if (tmp_path / "x.pth").write_bytes(b"x") else None
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    with pytest.raises(ConfigError, match="cannot read"):
        load_lpips(bad)


def test_lpips_matches_reference_package_for_same_backbone(alex_file):
    import lpips

    net = load_lpips(alex_file)
    assert isinstance(net, LPIPSAlex)
    ref = lpips.LPIPS(net="alex", pnet_rand=True, verbose=False)
    ref_convs = [
        m
        for s in (ref.net.slice1, ref.net.slice2, ref.net.slice3, ref.net.slice4, ref.net.slice5)
        for m in s
        if isinstance(m, torch.nn.Conv2d)
    ]
    ours = [m for m in net.features if isinstance(m, torch.nn.Conv2d)]
    for a, b in zip(ref_convs, ours, strict=True):
        a.load_state_dict(b.state_dict())
    g = torch.Generator().manual_seed(1)
    x, y = torch.rand(3, 3, 64, 64, generator=g), torch.rand(3, 3, 64, 64, generator=g)
    with torch.no_grad():
        want = ref(x, y, normalize=True).flatten()
    assert net(x, y).tolist() == pytest.approx(want.tolist(), rel=1e-4)
    assert net(x, x).abs().max().item() < 1e-6
    video = torch.rand(2, 3, 3, 32, 32, generator=g)
    assert lpips_per_clip(net, video, video.flip(0), batch_size=4).shape == (2,)
    with pytest.raises(ValueError, match="at least 32x32"):
        lpips_per_clip(net, video[..., :16, :16], video[..., :16, :16])


def test_frames_too_small_for_alexnet_make_lpips_unavailable(alex_file):
    x = torch.rand(2, 3, 3, 16, 16)
    ev = VideoEvaluator(EvalConfig(lpips_alexnet=str(alex_file)), i3d_net=Unavailable("fvd", "off"))
    ev.update(x, x)
    r = ev.result()["metrics"]
    assert not r["lpips"]["available"] and "16x16" in r["lpips"]["reason"] and r["fvd"]["reason"] == "off"


def test_i3d_shapes_and_fvd_plumbing(i3d_file):
    net = load_i3d(i3d_file)
    assert isinstance(net, InceptionI3d) and not net.training
    g = torch.Generator().manual_seed(2)
    video = torch.rand(3, 16, 3, 32, 32, generator=g)
    out = net(torch.rand(1, 3, 16, 32, 32) * 2 - 1)
    assert out["pool"].shape == (1, 1024) and out["logits"].shape == (1, 400)
    feats = i3d_features(net, video, size=32, kind="logits", batch_size=2)
    assert feats.shape == (3, 400) and np.isfinite(feats).all()
    assert fvd_from_features(feats, feats) == pytest.approx(0.0, abs=1e-3)


def test_evaluator_reports_lpips_and_fvd_when_weights_load(alex_file, i3d_file):
    cfg = EvalConfig(lpips_alexnet=str(alex_file), i3d=str(i3d_file), fvd_size=32, fvd_features="pool")
    ev = VideoEvaluator(cfg)
    g = torch.Generator().manual_seed(3)
    for b in (2, 1):  # two batches accumulate
        t = torch.rand(b, 5, 3, 32, 32, generator=g)
        ev.update((t + 0.1).clamp(0, 1), t)
    r = ev.result()
    assert r["metrics"]["lpips"]["available"] and r["metrics"]["lpips"]["n"] == 3
    fvd = r["metrics"]["fvd"]
    assert fvd["available"] and fvd["n"] == 3 and np.isfinite(fvd["value"]) and "biased" in fvd["note"]


def test_convert_torch_state_dicts(tmp_path):
    torch.manual_seed(0)
    net = InceptionI3d()
    src = tmp_path / "rgb_imagenet.pt"
    torch.save({f"module.{k}": v for k, v in net.state_dict().items()}, src)
    dst = convert("i3d", src, tmp_path / "i3d.safetensors")
    loaded = load_i3d(dst)
    key = "Mixed_4c.b1b.bn.running_mean"
    assert torch.equal(loaded.state_dict()[key], net.state_dict()[key])
    del_one = {k: v for k, v in net.state_dict().items() if not k.startswith("logits")}
    torch.save(del_one, src)
    with pytest.raises(ConfigError, match="logits.conv3d"):
        convert("i3d", src, tmp_path / "i3d2.safetensors")
    assert not (tmp_path / "i3d2.safetensors").exists()
