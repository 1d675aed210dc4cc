"""Benchmark the video generators: training speed against diffusers' CogVideoX block, matmul efficiency, plan latency.

In one run, each measurement in a fresh subprocess (so its peak memory is its own):
1. the machine's matmul peak (best of square float32 GEMMs);
2. training samples/s of the dit-small denoiser against diffusers' CogVideoXTransformer3DModel built
   at the same width, depth, heads, patch size, latent grid and text length (target: ratio >= 1),
   each as forward + backward + AdamW step on the latent; the FLOPs of a step (counted by
   torch.utils.flop_counter) over its time give the fraction of the matmul peak it reaches;
3. the full dit-small training step (autoencoder encodes included), for reference;
4. the latency of one plan: text-to-flow then flow-to-video, 17 frames at 64x64, 10 DDIM steps
   each, batch 1 (target < 1 s), and its peak memory.

    .venv/bin/python benchmarks/bench_generator.py           # the reported numbers (size small, batch 8)
    .venv/bin/python benchmarks/bench_generator.py --quick   # smaller and fewer repetitions: checks it runs

Run it on an idle machine; on a shared CPU only the ratios measured within one run mean something.
Peak memory is the subprocess's peak RSS on CPU and torch's peak allocation on CUDA.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def _sync(device: str) -> None:
    import torch

    if device == "cuda":
        torch.cuda.synchronize()


def _peak_mb(device: str) -> float:
    import torch

    if device == "cuda":
        return torch.cuda.max_memory_allocated() / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def _timed(fn, device: str, warmup: int, reps: int) -> float:
    """Best seconds of ``reps`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(reps):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return best


def matmul_peak(args) -> dict:
    import torch

    n = args.matmul_size
    a = torch.randn(n, n, device=args.device)
    b = torch.randn(n, n, device=args.device)
    sec = _timed(lambda: a @ b, args.device, 2, args.reps * 3)
    return {"matmul_n": n, "peak_gflops": 2 * n**3 / sec / 1e9}


def _generator_config(args) -> dict:
    return {"size": args.size, "frames": 17, "height": 64, "width": 64, "first_frame_pixels": args.first_frame_pixels}


def _train_step_fn(model_step, params, device):
    import torch

    opt = torch.optim.AdamW(params, lr=1e-4)

    def step():
        opt.zero_grad(set_to_none=True)
        loss = model_step()
        loss.backward()
        opt.step()

    return step


def _count_flops(fn) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return float(counter.get_total_flops())


def denoiser_speed(args, which: str) -> dict:
    """samples/s of one training step of the bare denoiser (ours or diffusers' CogVideoX) on latents."""
    import torch

    from cogrobot.registry import get_registry

    torch.manual_seed(0)
    reg = get_registry()
    gen = reg.build("generator", "dit-small", _generator_config(args), text_dim=args.text_dim).to(args.device)
    dit = gen.dit
    c, f, h, w = gen.latent_shape
    cin, b, L = dit.in_channels, args.batch, args.text_tokens
    x = torch.randn(b, cin, f, h, w, device=args.device)
    target = torch.randn(b, c, f, h, w, device=args.device)
    text = torch.randn(b, L, args.text_dim, device=args.device)
    mask = torch.ones(b, L, dtype=torch.bool, device=args.device)
    t = torch.randint(0, 1000, (b,), device=args.device)
    width, depth, heads = dit.x_embed.out_features, len(dit.blocks), dit.blocks[0].heads
    if which == "dit-small":
        model = dit.train()

        def loss():
            return torch.nn.functional.mse_loss(model(x, t, text, mask), target)
    else:
        from diffusers import CogVideoXTransformer3DModel

        model = (
            CogVideoXTransformer3DModel(
                num_attention_heads=heads,
                attention_head_dim=width // heads,
                in_channels=cin,
                out_channels=c,
                time_embed_dim=width,
                text_embed_dim=args.text_dim,
                num_layers=depth,
                sample_width=w,
                sample_height=h,
                sample_frames=17,
                patch_size=dit.patch,
                max_text_seq_length=L,
                temporal_compression_ratio=4,
            )
            .to(args.device)
            .train()
        )
        xb = x.transpose(1, 2).contiguous()  # (B, F', C, h, w)
        tb = target.transpose(1, 2).contiguous()

        def loss():
            return torch.nn.functional.mse_loss(model(xb, text, t, return_dict=False)[0], tb)

    step = _train_step_fn(loss, list(model.parameters()), args.device)
    flops = _count_flops(lambda: loss().backward())
    sec = _timed(step, args.device, 1, args.reps)
    tokens = f * (h // dit.patch) * (w // dit.patch)
    return {
        "model": which,
        "width": width,
        "depth": depth,
        "heads": heads,
        "video_tokens": tokens,
        "text_tokens": L,
        "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
        "batch": b,
        "step_s": sec,
        "samples_per_s": b / sec,
        "gflop_per_step": flops / 1e9,
        "gflops": flops / sec / 1e9,
        "peak_mb": _peak_mb(args.device),
    }


def full_generator_speed(args) -> dict:
    """samples/s of dit-small's whole loss (two autoencoder encodes + denoiser), concat conditioner."""
    import torch

    from cogrobot.core import VideoBatch
    from cogrobot.registry import get_registry

    torch.manual_seed(0)
    reg = get_registry()
    cls = reg.get("generator", "dit-small")
    cfg = cls.parse_config(_generator_config(args))
    lc, cd = cls.conditioner_dims(cfg)
    cond = reg.build("conditioner", "concat", latent_channels=lc, context_dim=cd)
    gen = cls(cfg, conditioner=cond, text_dim=args.text_dim).to(args.device).train()
    b, d = args.batch, args.device
    video = torch.rand(b, 17, 3, 64, 64, device=d) * 2 - 1
    batch = VideoBatch(
        video[:, 0],
        video,
        torch.randn(b, args.text_tokens, args.text_dim, device=d),
        torch.ones(b, args.text_tokens, dtype=torch.bool, device=d),
        video.flip(1),
    )
    step = _train_step_fn(lambda: gen.loss(batch), gen.trainable_parameters(), d)
    sec = _timed(step, d, 1, args.reps)
    return {"batch": b, "step_s": sec, "samples_per_s": b / sec, "peak_mb": _peak_mb(d)}


def plan_latency(args) -> dict:
    """Seconds for text-to-flow then flow-to-video (17 x 64 x 64, ``plan_steps`` DDIM steps each, batch 1)."""
    import torch

    from cogrobot.registry import get_registry

    torch.manual_seed(0)
    reg = get_registry()
    cls = reg.get("generator", "dit-small")
    cfg = cls.parse_config(_generator_config(args))
    lc, cd = cls.conditioner_dims(cfg)
    d = args.device

    def make(cond_name):
        cond = reg.build("conditioner", cond_name, latent_channels=lc, context_dim=cd)
        return cls(cfg, conditioner=cond, text_dim=args.text_dim).to(d).eval()

    t2f, f2v = make("none"), make("concat")
    frame = torch.rand(1, 3, 64, 64, device=d) * 2 - 1
    text = torch.randn(1, args.text_tokens, args.text_dim, device=d)
    mask = torch.ones(1, args.text_tokens, dtype=torch.bool, device=d)
    parts = {}

    def plan():
        with torch.inference_mode():
            t0 = time.perf_counter()
            flow = t2f.sample(frame, text, mask, steps=args.plan_steps)
            _sync(d)
            parts["text_to_flow_s"] = time.perf_counter() - t0
            video = f2v.sample(frame, text, mask, flow, steps=args.plan_steps)
            _sync(d)
            parts["flow_to_video_s"] = time.perf_counter() - t0 - parts["text_to_flow_s"]
            assert video.shape == (1, 17, 3, 64, 64)

    sec = _timed(plan, d, 1, args.reps)
    return {"plan_s": sec, "steps_each": args.plan_steps, **parts, "target_s": 1.0, "peak_mb": _peak_mb(d)}


def _child(name: str, args, queue) -> None:
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    fn = {
        "peak": matmul_peak,
        "ours": lambda a: denoiser_speed(a, "dit-small"),
        "cogvideox": lambda a: denoiser_speed(a, "cogvideox"),
        "full": full_generator_speed,
        "plan": plan_latency,
    }
    queue.put(fn[name](args))


def run_isolated(name: str, args) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(name, args, queue))
    proc.start()
    result = queue.get()
    proc.join()
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small batch and few repetitions: checks that it runs")
    ap.add_argument("--size", default="small", help="dit-small size preset (tiny, small, medium, base)")
    ap.add_argument("--batch", type=int, default=None, help="training batch (default 8, quick 2)")
    ap.add_argument("--device", default="cuda" if _cuda() else "cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    ap.add_argument("--out", default="", help="also write the results as JSON here")
    ap.add_argument(
        "--first-frame-pixels",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="dit-small's first_frame_pixels, on in the shipped configs (--no-first-frame-pixels: as before session 4)",
    )
    args = ap.parse_args()
    args.batch = args.batch or (2 if args.quick else 8)
    args.reps = 1 if args.quick else 5
    args.matmul_size = 512 if args.quick else 2048
    args.text_dim, args.text_tokens, args.plan_steps = 384, 32, 10

    res = {"device": args.device, "size": args.size, "quick": args.quick, "first_frame_pixels": args.first_frame_pixels}
    for name in ("peak", "ours", "cogvideox", "full", "plan"):
        res[name] = run_isolated(name, args)
        print(
            f"[{name}] " + json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in res[name].items()}),
            flush=True,
        )
    peak = res["peak"]["peak_gflops"]
    ours, ref = res["ours"], res["cogvideox"]
    res["summary"] = {
        "train_speed_ratio_ours_over_cogvideox": ours["samples_per_s"] / ref["samples_per_s"],
        "fraction_of_matmul_peak_ours": ours["gflops"] / peak,
        "fraction_of_matmul_peak_cogvideox": ref["gflops"] / peak,
        "plan_latency_s": res["plan"]["plan_s"],
        "plan_under_1s": res["plan"]["plan_s"] < 1.0,
    }
    print("\nsummary")
    for k, v in res["summary"].items():
        print(f"  {k:42s} {v:.3f}" if isinstance(v, float) else f"  {k:42s} {v}")
    if args.out:
        from cogrobot.io import write_json

        write_json(args.out, res)


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


if __name__ == "__main__":
    main()
