"""The policies' fast paths compute what the plain modules compute: batched-GEMM convolutions, FiLM
parameters shared over the denoising steps, the encoders' parameter names."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from cogrobot.nn import FiLMResBlock1d
from cogrobot.policy.encoders import GEMM_MAX_POSITIONS, BatchGemmConv2d, ResNet18Encoder
from cogrobot.policy.model import TINY
from cogrobot.registry import get_registry


@pytest.mark.parametrize(
    "cin, cout, k, stride, pad, size, bias",
    [
        (8, 16, 3, 1, 1, 2, False),  # 2x2 output: one matrix product
        (8, 16, 3, 2, 1, 8, True),  # strided, 4x4 output
        (8, 16, 1, 2, 0, 4, False),  # 1x1 downsample
        (4, 8, 3, 1, 1, 9, True),  # 81 positions: Conv2d's own kernel
    ],
)
def test_batch_gemm_conv_matches_conv2d_forward_and_gradients(cin, cout, k, stride, pad, size, bias):
    torch.manual_seed(0)
    ref = nn.Conv2d(cin, cout, k, stride, pad, bias=bias)
    gemm = BatchGemmConv2d(cin, cout, k, stride, pad, bias=bias)
    gemm.load_state_dict(ref.state_dict())
    x = torch.randn(3, cin, size, size)
    xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
    ya, yb = ref(xa), gemm(xb)
    assert ya.shape == yb.shape
    if ya.shape[-1] * ya.shape[-2] > GEMM_MAX_POSITIONS:
        assert torch.equal(ya, yb)  # the fallback is Conv2d itself
    torch.testing.assert_close(yb, ya, rtol=1e-5, atol=1e-5)
    g = torch.randn_like(ya)
    ya.backward(g)
    yb.backward(g)
    torch.testing.assert_close(xb.grad, xa.grad, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(gemm.weight.grad, ref.weight.grad, rtol=1e-4, atol=1e-4)


def test_encoder_keeps_torchvision_parameter_names_and_outputs():
    from torchvision.models import resnet18

    torch.manual_seed(0)
    enc = ResNet18Encoder(norm="batch")
    torch.manual_seed(0)
    tv = resnet18(weights=None).eval()
    names = {k for k in tv.state_dict() if not k.startswith("fc.")}
    assert {k.removeprefix("net.") for k in enc.state_dict()} == names  # same init draws, same names
    assert any(isinstance(m, BatchGemmConv2d) for m in enc.modules())
    enc.eval()
    x = torch.rand(2, 3, 58, 58)
    tv.fc = nn.Identity()
    with torch.no_grad():
        want = tv((x - enc.mean) / enc.std)
        torch.testing.assert_close(enc(x), want, rtol=1e-4, atol=1e-4)


def test_film_block_forward_is_modulation_then_modulated():
    torch.manual_seed(0)
    block = FiLMResBlock1d(6, 8, 10, kernel_size=3, groups=2)
    x, cond = torch.randn(2, 6, 8), torch.randn(2, 10)
    assert torch.equal(block(x, cond), block.modulated(x, *block.modulation(cond)))


@pytest.mark.parametrize("name", ["goal-diffusion", "diffusion-policy"])
def test_predict_matches_a_step_by_step_ddim_loop(name):
    """predict computes the FiLM parameters of all steps at once; the plain loop calls the denoiser per step."""
    torch.manual_seed(0)
    policy = get_registry().build("policy", name, {**TINY, "inference_steps": 4}, action_dim=5, state_dim=6).eval()
    g = torch.Generator().manual_seed(1)
    s = policy.image_size
    images, state = torch.rand(3, 2, 3, s, s, generator=g), torch.rand(3, 2, 6, generator=g)
    goal = torch.rand(3, 3, s, s, generator=g) if policy.uses_goal else None
    got = policy.predict(images, state, goal, generator=torch.Generator().manual_seed(2))

    gen = torch.Generator().manual_seed(2)
    with torch.no_grad():
        cond = policy.condition(images, state, goal)
        x = torch.randn((3, policy.action_steps, 5), generator=gen)
        sched = policy.sample_scheduler
        sched.set_timesteps(policy.config.inference_steps)
        for t in sched.timesteps:
            x = sched.step(policy.denoiser(x, t.expand(3), cond), t, x, generator=gen).prev_sample
    torch.testing.assert_close(got, policy.action_norm.unnormalize(x), rtol=1e-5, atol=1e-5)


def tiny_goal_policy():
    torch.manual_seed(0)
    return get_registry().build("policy", "goal-diffusion", TINY, action_dim=5, state_dim=6).eval()


def test_traced_denoiser_matches_eager_and_follows_the_weights():
    policy = tiny_goal_policy()
    unet = policy.denoiser
    names = set(policy.state_dict())
    with torch.no_grad():
        cond = torch.randn(3, policy.cond_dim)
        mods = unet.modulations(torch.tensor([3, 7, 11]), cond)
        x = torch.randn(3, policy.action_steps, 5)
        torch.testing.assert_close(unet.traced_denoise(x, mods), unet.denoise(x, mods), rtol=1e-6, atol=1e-6)
        assert set(policy.state_dict()) == names  # the trace is no submodule: checkpoints are unchanged
        for p in unet.parameters():  # in-place updates, as an optimiser or load_state_dict makes them
            p.mul_(0.5)
        one = [(gain[:1], shift[:1]) for gain, shift in mods]  # another batch size, the same trace
        torch.testing.assert_close(unet.traced_denoise(x[:1], one), unet.denoise(x[:1], one), rtol=1e-6, atol=1e-6)


def test_predict_gives_the_same_chunks_before_and_after_it_starts_tracing():
    policy = tiny_goal_policy()
    g = torch.Generator().manual_seed(1)
    s = policy.image_size
    images, state = torch.rand(2, 2, 3, s, s, generator=g), torch.rand(2, 2, 6, generator=g)
    goal = torch.rand(2, 3, s, s, generator=g)
    chunks = [policy.predict(images, state, goal, generator=torch.Generator().manual_seed(2)) for _ in range(4)]
    assert policy.trace_denoiser_after is not None and policy.denoiser._traces  # the last calls were traced
    for chunk in chunks[1:]:
        torch.testing.assert_close(chunk, chunks[0], rtol=1e-6, atol=1e-6)
