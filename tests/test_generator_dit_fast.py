"""The DiT's fast paths compute what the plain module computed: the same state-dict names (old
checkpoints load), the same outputs and gradients, eager and compiled, and sampling with the
context computed once per sample gives the samples of step-by-step denoising."""

from __future__ import annotations

import json
import warnings

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from cogrobot import runtime
from cogrobot.models import dit as dit_module
from cogrobot.models.dit import VideoDiT, modulate
from cogrobot.nn import gelu_tanh, patchify, sincos, sincos_3d, unpatchify
from cogrobot.registry import get_registry


# ---------------------------------------------------------------------------------------- the module as it was
class OldBlock(nn.Module):
    """DiTBlock before the speed work (commit 16848c1), verbatim but for its name."""

    def __init__(self, dim, heads, mlp_ratio=4.0):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.norm_ctx = nn.LayerNorm(dim, eps=1e-6)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.kv_ctx = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))

    def forward(self, x, c, ctx, mask):
        b, n, d = x.shape
        h, dh = self.heads, d // self.heads
        shift1, scale1, gate1, shift2, scale2, gate2 = self.ada(c)[:, None].chunk(6, dim=-1)
        q, k, v = self.qkv(modulate(self.norm1(x), shift1, scale1)).view(b, n, 3, h, dh).permute(2, 0, 3, 1, 4)
        kc, vc = self.kv_ctx(self.norm_ctx(ctx)).view(b, -1, 2, h, dh).permute(2, 0, 3, 1, 4)
        k, v = torch.cat([k, kc], dim=2), torch.cat([v, vc], dim=2)
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        x = x + gate1 * self.proj(a.transpose(1, 2).reshape(b, n, d))
        return x + gate2 * self.mlp(modulate(self.norm2(x), shift2, scale2))


class OldFinal(nn.Module):
    def __init__(self, dim, patch, out_channels):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))
        self.linear = nn.Linear(dim, patch * patch * out_channels)

    def forward(self, x, c):
        shift, scale = self.ada(c)[:, None].chunk(2, dim=-1)
        return self.linear(modulate(self.norm(x), shift, scale))


class OldTimestep(nn.Module):
    def __init__(self, dim, freq_dim=256):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, t):
        return self.mlp(sincos(t, self.freq_dim))


class OldDiT(nn.Module):
    """VideoDiT before the speed work: one forward, context trimmed, mask only where needed."""

    def __init__(self, cin, cout, grid, text_dim, hidden=32, depth=2, heads=2, patch=2):
        super().__init__()
        f, h, w = grid
        self.cout, self.patch = cout, patch
        self.x_embed = nn.Linear(cin * patch * patch, hidden)
        self.register_buffer("pos", sincos_3d(f, h // patch, w // patch, hidden)[None], persistent=False)
        self.t_embed = OldTimestep(hidden)
        self.text_proj = nn.Linear(text_dim, hidden)
        self.text_pool = nn.Sequential(nn.SiLU(), nn.Linear(hidden, hidden))
        self.blocks = nn.ModuleList(OldBlock(hidden, heads) for _ in range(depth))
        self.final = OldFinal(hidden, patch, cout)

    def forward(self, x, t, text, text_mask, tokens=None):
        _, _, f, h, w = x.shape
        x = self.x_embed(patchify(x, self.patch)) + self.pos
        txt = self.text_proj(text)
        m = text_mask.to(txt.dtype)[..., None]
        pooled = (txt * m).sum(1) / m.sum(1).clamp_min(1.0)
        c = self.t_embed(t) + self.text_pool(pooled)
        ctx, ctx_mask = txt, text_mask.bool()
        if tokens is not None:
            ctx = torch.cat([txt, tokens], dim=1)
            ctx_mask = torch.cat([ctx_mask, ctx_mask.new_ones(tokens.shape[:2])], dim=1)
        used = ctx_mask.any(0)
        if not bool(used.all()):
            ctx, ctx_mask = ctx[:, used], ctx_mask[:, used]
        mask = None
        if not bool(ctx_mask.all()):
            mask = torch.cat([ctx_mask.new_ones(x.shape[:2]), ctx_mask], dim=1)[:, None, None, :]
        for block in self.blocks:
            x = block(x, c, ctx, mask)
        return unpatchify(self.final(x, c), self.cout, f, h, w, self.patch)


# ---------------------------------------------------------------------------------------- fixtures
GRID, CIN, COUT, TEXT_DIM = (3, 4, 4), 6, 3, 8


def assert_grads_close(new: nn.Module, old: nn.Module, rel: float = 1e-4) -> None:
    """Every parameter's gradient equal to float rounding: max |difference| within ``rel`` of the largest entry.

    (Large random weights make gradients of ~100 from sums of many terms; an element-wise tolerance would
    hold the near-zero entries to a precision their summation order never had.)
    """
    grads = dict(new.named_parameters())
    for name, p in old.named_parameters():
        diff = (grads[name].grad - p.grad).abs().max().item()
        assert diff <= rel * p.grad.abs().max().item() + 1e-7, f"{name}: max difference {diff}"


def pair(seed: int = 0):
    """An old-style module with random (non-zero) weights and today's VideoDiT loaded from its state dict."""
    torch.manual_seed(seed)
    old = OldDiT(CIN, COUT, GRID, TEXT_DIM)
    for p in old.parameters():
        nn.init.normal_(p, std=0.2)
    new = VideoDiT(CIN, COUT, GRID, TEXT_DIM, hidden_size=32, depth=2, heads=2)
    new.load_state_dict(old.state_dict())  # strict: the same names and shapes
    return old, new


def inputs(b: int = 3, tokens: bool = False, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, CIN, *GRID, generator=g)
    t = torch.randint(0, 1000, (b,), generator=g)
    text = torch.randn(b, 5, TEXT_DIM, generator=g)
    mask = torch.tensor([[1, 1, 1, 0, 0], [1, 1, 0, 0, 0], [1, 1, 1, 1, 0]], dtype=torch.bool)[:b]
    tok = torch.randn(b, 4, 32, generator=g) if tokens else None
    return x, t, text, mask, tok


@pytest.fixture(autouse=True)
def float32(monkeypatch):
    """The comparisons with the old module are float32's: on a CPU with native bf16 the DiT's core would run
    under bf16 autocast (cogrobot.runtime.bf16_autocast); the bf16 test below sets the variable itself."""
    monkeypatch.setenv(runtime.PRECISION_ENV, "fp32")


@pytest.fixture
def compile_mode(monkeypatch):
    def set_mode(mode):
        monkeypatch.setenv("COGROBOT_COMPILE", mode)

    monkeypatch.setitem(dit_module._COMPILED, "fn", None)
    monkeypatch.setitem(runtime._COMPILE_FAILURE, "why", None)
    return set_mode


# ---------------------------------------------------------------------------------------- tests
def test_state_dict_names_are_unchanged_so_old_checkpoints_load():
    old, new = pair()
    assert list(old.state_dict()) == list(new.state_dict())
    for k, v in old.state_dict().items():
        assert torch.equal(v, new.state_dict()[k])


@pytest.mark.parametrize("tokens", [False, True])
def test_eager_forward_and_gradients_match_the_old_module(tokens, compile_mode):
    compile_mode("off")
    old, new = pair()
    args = inputs(tokens=tokens)
    out_old, out_new = old(*args), new(*args)
    torch.testing.assert_close(out_new, out_old, rtol=1e-5, atol=1e-5)
    out_old.square().mean().backward()
    out_new.square().mean().backward()
    assert_grads_close(new, old)


def test_gelu_tanh_is_the_tanh_gelu_eager_and_in_its_compiled_form():
    x = torch.linspace(-12, 12, 4001, dtype=torch.float32)
    torch.testing.assert_close(gelu_tanh(x), F.gelu(x, approximate="tanh"), rtol=0, atol=0)
    traced = torch.compile(gelu_tanh, backend="aot_eager", fullgraph=True)  # is_compiling(): the sigmoid form
    torch.testing.assert_close(traced(x), F.gelu(x, approximate="tanh"), rtol=1e-6, atol=1e-6)
    xr = x.clone().requires_grad_()
    (g_new,) = torch.autograd.grad(traced(xr).sum(), xr)
    (g_ref,) = torch.autograd.grad(F.gelu(xr, approximate="tanh").sum(), xr)
    torch.testing.assert_close(g_new, g_ref, rtol=1e-5, atol=1e-5)


def _aot_eager(monkeypatch):
    """The compiled path through dynamo and AOT autograd without Inductor's C++ (seconds, not a minute)."""
    fn = torch.compile(VideoDiT._core, dynamic=False, backend="aot_eager")
    monkeypatch.setitem(dit_module._COMPILED, "fn", fn)


def test_compiled_path_matches_the_old_module_in_training(compile_mode, monkeypatch):
    """Padded text (masked, not trimmed, when compiled) and conditioner tokens: the old module's numbers."""
    compile_mode("on")
    _aot_eager(monkeypatch)
    old, new = pair()
    args = inputs(tokens=True)
    out_new = new.train()(*args)
    assert runtime.compile_failure() is None
    out_old = old.train()(*args)
    torch.testing.assert_close(out_new, out_old, rtol=1e-5, atol=1e-5)
    out_old.square().mean().backward()
    out_new.square().mean().backward()
    assert_grads_close(new, old)
    assert list(new.state_dict()) == list(old.state_dict())  # nothing named _orig_mod


@pytest.mark.slow
def test_inductor_compiled_core_matches_eager(compile_mode):
    """The real compile (Inductor C++, about a minute on 2 cores): forward and gradients to rounding."""
    compile_mode("on")
    old, new = pair()
    args = inputs()
    out_new = new.train()(*args)
    assert runtime.compile_failure() is None
    out_old = old(*args)
    torch.testing.assert_close(out_new, out_old, rtol=1e-5, atol=1e-5)
    out_old.square().mean().backward()
    out_new.square().mean().backward()
    assert_grads_close(new, old)


def test_a_failing_compile_warns_once_and_runs_eagerly(compile_mode, monkeypatch):
    compile_mode("on")

    def broken(*a, **k):
        raise RuntimeError("no C++ compiler here\nsecond line")

    monkeypatch.setitem(dit_module._COMPILED, "fn", broken)
    old, new = pair()
    args = inputs()
    with pytest.warns(UserWarning, match="no C\\+\\+ compiler here"):
        out = new(*args)
    torch.testing.assert_close(out, old(*args), rtol=1e-5, atol=1e-5)
    assert "RuntimeError" in runtime.compile_failure()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        new(*args)  # no second warning, no second try


def test_auto_compiles_a_training_only_once_it_has_run_long_enough(compile_mode, monkeypatch):
    compile_mode("auto")
    _, new = pair()
    text, mask = inputs()[2:4]
    x, t = inputs()[:2]
    monkeypatch.setattr(dit_module, "COMPILE_AFTER_EVALUATIONS", 3)  # sampling: eager for its first 3 evaluations
    new.train()
    new.run(x, t, new.prepare(text, mask)).sum().backward()  # a training step's evaluation does not count
    new.eval()
    with torch.no_grad():
        for _ in range(3):
            ctx = new.prepare(text, mask)
            assert not ctx.compiled
            new.run(x, t, ctx)
    assert new._eager_evaluations == 3 and new.prepare(text, mask).compiled  # counted, not timed
    assert new._eager_train_macs == new.train_macs(text.shape[0], text.shape[1])  # the training step above
    new._eager_evaluations, new._eager_train_macs = 0, 0.0
    new.train()
    step = new.train_macs(text.shape[0], text.shape[1])  # one training step's work, counted as it runs eagerly
    assert step > 0 and new.train_macs(2 * text.shape[0], text.shape[1]) == 2 * step
    monkeypatch.setattr(dit_module, "COMPILE_AFTER_TRAIN_MACS", 2.5 * step)  # eager for 3 steps, then compiled
    assert [new.prepare(text, mask).compiled for _ in range(5)] == [False, False, False, True, True]
    assert new._eager_train_macs == 3 * step  # work, not seconds: the same switch on any machine and load
    with torch.no_grad():  # an evaluation inside a training counts as sampling: eager so far
        assert not new.prepare(text, mask).compiled
    compile_mode("off")
    assert not new.prepare(text, mask).compiled


def test_sampling_with_the_context_prepared_once_gives_the_step_by_step_samples(compile_mode):
    """sample() computes the text part and the context keys/values once; the old loop called denoise per step."""
    compile_mode("off")
    reg = get_registry()
    cls = reg.get("generator", "dit-small")
    cfg = cls.parse_config(cls.test_params)
    lc, cd = cls.conditioner_dims(cfg)
    for name in ("concat", "cross-attention"):
        cond = reg.build("conditioner", name, latent_channels=lc, context_dim=cd)
        torch.manual_seed(0)
        gen = cls(cfg, conditioner=cond, text_dim=8).eval()
        for p in gen.dit.parameters():
            nn.init.normal_(p, std=0.05)
        f, h, w = gen.video_shape
        g = torch.Generator().manual_seed(3)
        frame = torch.rand(2, 3, h, w, generator=g) * 2 - 1
        flow = torch.rand(2, f, 3, h, w, generator=g) * 2 - 1
        text = torch.randn(2, 5, 8, generator=g)
        mask = torch.tensor([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1]], dtype=torch.bool)
        new = gen.sample(frame, text, mask, flow, steps=2, generator=torch.Generator().manual_seed(7))
        # the loop as it was: denoise() with the raw text at every step
        with torch.no_grad():
            inpaint = gen.first_frame_condition(frame)
            flow_latent = gen._flow_latent(flow)
            tokens = gen._tokens(flow_latent)
            ddim = gen.sample_scheduler(2)
            x = torch.randn((2, *gen.latent_shape), generator=torch.Generator().manual_seed(7))
            for t in ddim.timesteps:
                tt = torch.full((2,), int(t), dtype=torch.long)
                pred = gen.denoise(gen._model_input(x, flow_latent, inpaint), tt, text, mask, tokens)
                x = ddim.step(pred.float(), int(t), x.float()).prev_sample
            ref = gen.decode(x).clamp(-1, 1)
        torch.testing.assert_close(new, ref, rtol=0, atol=1e-6, msg=name)


def test_bf16_autocast_follows_the_cpu_and_stays_close_to_float32(compile_mode, monkeypatch):
    """auto: bf16 only with native support (this test forces it, emulated): the same function to bf16 precision."""
    from cogrobot import runtime

    compile_mode("off")
    monkeypatch.delenv(runtime.PRECISION_ENV, raising=False)
    assert runtime.bf16_autocast() == runtime.native_bf16()
    monkeypatch.setenv(runtime.PRECISION_ENV, "fp32")
    assert not runtime.bf16_autocast()
    _, new = pair()
    args = inputs(tokens=True)
    ref = new(*args)
    monkeypatch.setenv(runtime.PRECISION_ENV, "bf16")
    out = new(*args)
    assert out.dtype == torch.bfloat16
    assert (out.float() - ref).abs().max() <= 0.05 * ref.abs().max()
    with torch.no_grad():  # the sampling path: context keys/values cached under the same autocast
        ctx = new.eval().prepare(args[2], args[3], args[4], cache_kv=True)
        step = new.run(args[0], args[1], ctx)
    assert step.dtype == torch.bfloat16 and (step.float() - ref).abs().max() <= 0.05 * ref.abs().max()


def test_compiled_training_resumes_exports_and_reloads_like_eager(compile_mode, monkeypatch, tmp_path):
    """The Trainer over a compiled dit-small: EMA, a checkpoint, resume to the same losses, a loadable export."""
    from safetensors.torch import load_file

    from cogrobot import checkpoint
    from cogrobot.config.train import TrainConfig
    from cogrobot.core import VideoBatch
    from cogrobot.train.data import IndexedLoaderFactory
    from cogrobot.train.loop import Trainer, TrainTask

    compile_mode("on")
    _aot_eager(monkeypatch)
    reg = get_registry()
    cls = reg.get("generator", "dit-small")
    g = torch.Generator().manual_seed(0)
    shape = cls(cls.test_params, text_dim=8).latent_shape
    inpaint = (1 + shape[0], *shape[1:])
    items = [
        {"video": torch.randn(shape, generator=g), "first": torch.randn(inpaint, generator=g), "n": 2 + i % 4}
        for i in range(8)
    ]

    def collate(batch):
        mask = torch.arange(5)[None] < torch.tensor([b["n"] for b in batch])[:, None]
        latents = {
            "video": torch.stack([b["video"] for b in batch]),
            "first_frame": torch.stack([b["first"] for b in batch]),
        }
        return VideoBatch(None, None, torch.ones(len(batch), 5, 8), mask, latents=latents)

    def fit(out, steps, resume=False):
        torch.manual_seed(0)
        gen = cls(cls.test_params, text_dim=8)
        task = TrainTask("sft", gen, gen.loss, IndexedLoaderFactory(items, 4, seed=1, collate=collate), 4)
        cfg = TrainConfig(steps=steps, batch_size=4, warmup_steps=1, log_every=1, checkpoint_every=2, progress=False)
        Trainer(task, cfg, out, seed=1, resume=resume, log=lambda m: None).fit()
        return [json.loads(line)["loss"] for line in (out / "log.jsonl").read_text().splitlines()], gen

    full, gen = fit(tmp_path / "full", 4)
    assert runtime.compile_failure() is None
    fit(tmp_path / "part", 2)
    part, _ = fit(tmp_path / "part", 4, resume=True)
    assert part == full
    exported = load_file(str(tmp_path / "full" / "model" / "model.safetensors"))
    assert set(exported) == set(gen.state_dict()) and not any("_orig_mod" in k for k in exported)
    loaded = checkpoint.load(tmp_path / "full" / "model", registry=reg)
    for k, v in loaded.state_dict().items():
        assert torch.equal(v, exported[k])
    compile_mode("off")  # the eager run of the same recipe: the same curve to float rounding
    eager, _ = fit(tmp_path / "eager", 4)
    assert eager == pytest.approx(full, rel=1e-4)
