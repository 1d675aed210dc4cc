"""Every conditioner trains with both generators: loss, backward, optimiser steps, flow reaching the output."""

import pytest
import torch

from cogrobot.assembler import build_generator
from cogrobot.config import ComponentSpec
from cogrobot.core import VideoBatch
from cogrobot.registry import get_registry

REG = get_registry()
PAIRS = [(g, c) for g in ("dit-small", "cogvideox") for c in REG.names("conditioner")]
TEXT_DIM = 8


def build(gen_name: str, cond_name: str, seed: int = 0, **params):
    """``gen_name`` at its test sizes with ``params`` changed, wired to ``cond_name`` as the assembler wires it."""
    spec = ComponentSpec(type=gen_name, params={**REG.get("generator", gen_name).test_params, **params})
    return build_generator(REG, spec, ComponentSpec(type=cond_name), TEXT_DIM, seed=seed)


def batch_for(gen, b: int = 2, seed: int = 0) -> VideoBatch:
    f, h, w = gen.video_shape
    g = torch.Generator().manual_seed(seed)
    video = torch.rand(b, f, 3, h, w, generator=g) * 2 - 1
    flow = torch.rand(b, f, 3, h, w, generator=g) * 2 - 1 if gen.uses_flow else None
    mask = torch.ones(b, 3, dtype=torch.bool)
    mask[0, 2] = False
    return VideoBatch(video[:, 0], video, torch.randn(b, 3, TEXT_DIM, generator=g), mask, flow)


@pytest.mark.parametrize(("gen_name", "cond_name"), PAIRS, ids=[f"{g}+{c}" for g, c in PAIRS])
def test_pair_trains_and_samples(gen_name, cond_name):
    gen = build(gen_name, cond_name).train()
    batch = batch_for(gen)
    opt = torch.optim.Adam(gen.trainable_parameters(), lr=1e-2)
    for _ in range(3):
        loss = gen(batch)  # forward == loss (DDP calls it this way)
        assert loss.ndim == 0 and torch.isfinite(loss)
        opt.zero_grad()
        loss.backward()
        opt.step()
    cond_params = [p for p in gen.conditioner.parameters() if p.requires_grad]
    assert all(p.grad is not None for p in cond_params), "conditioner weights are not trained with the generator"

    gen.eval()
    c, f, h, w = gen.latent_shape
    g = torch.Generator().manual_seed(1)
    noisy = torch.randn(2, c, f, h, w, generator=g)
    t = torch.tensor([500, 20])
    inpaint = gen.first_frame_condition(batch.first_frame)
    assert inpaint.shape == (2, 1 + c, f, h, w)

    def predict(flow_latent):
        with torch.no_grad():
            x = gen._model_input(noisy, flow_latent, inpaint)
            return gen.denoise(x, t, batch.text, batch.text_mask, gen._tokens(flow_latent))

    if gen.uses_flow:  # after training, a different flow must change the prediction
        fa, fb = torch.randn(2, 2, c, f, h, w, generator=g)
        assert (predict(fa) - predict(fb)).abs().max() > 1e-6, "the flow latent does not reach the denoiser"
    else:  # no flow: the denoiser sees [noisy | mask | first-frame latent] only
        assert gen._flow_latent(torch.zeros(2, *gen.video_shape[:1], 3, *gen.video_shape[1:])) is None
        assert gen._model_input(noisy, None, inpaint).shape[1] == 2 * c + 1
        assert predict(None).shape == noisy.shape

    out = gen.sample(
        batch.first_frame,
        batch.text,
        batch.text_mask,
        batch.condition,
        steps=2,
        generator=torch.Generator().manual_seed(3),
    )
    assert out.shape == (2, *gen.video_shape[:1], 3, *gen.video_shape[1:])
    assert out.abs().max() <= 1 and torch.isfinite(out).all()


@pytest.mark.parametrize("gen_name", ["dit-small", "cogvideox"])
def test_flow_conditioned_generator_needs_the_flow(gen_name):
    gen = build(gen_name, "concat")
    batch = batch_for(gen)
    batch.condition = None
    with pytest.raises(ValueError, match="needs the flow video"):
        gen.loss(batch)
