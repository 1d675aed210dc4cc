"""Benchmark the video generators: training speed against diffusers' CogVideoX block, matmul efficiency, plan latency.

Every measurement runs in a fresh subprocess (its own peak memory, its own thread policy, and, for
the baseline commit, its own source tree), in rounds that interleave the settings compared, and
the summary gives medians over the rounds with each ratio taken within a round:

1. the machine's matmul peak (best of square float32 GEMMs);
2. training samples/s of the dit-small denoiser, eager and compiled (``torch.compile``, its
   compile seconds and the steps it takes to earn them back), against diffusers'
   CogVideoXTransformer3DModel built at the same width, depth, heads, patch size, latent grid and
   text length (target: ours >= 2x), each as forward + backward + AdamW step on the latent; the
   FLOPs of a step (torch.utils.flop_counter, with attention counted: torch counts the CPU flash
   attention kernel as 0, so the GEMM-only figure is given too) over its time give the fraction of
   the matmul peak (target >= 0.6);
3. the full dit-small training step (autoencoder encodes included), for reference;
4. one plan: text-to-flow then flow-to-video, 17 frames at 64x64, 10 DDIM steps each, batch 1
   (target < 0.3 s and >= 1.5x the baseline commit's code, run from a ``git worktree`` of it at the
   same thread count), eager and compiled;
5. ``--busy``: the same with a CPU hog pinned to one core, under three thread policies: torch's
   default (all cores, OpenMP's own spin-waiting: what the code did before cogrobot.runtime), the
   default now (cogrobot.runtime: bounded spinning, the cores the hog leaves free) and one thread.

    nice .venv/bin/python benchmarks/bench_generator.py                  # the reported numbers (3 rounds)
    nice .venv/bin/python benchmarks/bench_generator.py --busy           # + the busy-machine comparison
    nice .venv/bin/python benchmarks/bench_generator.py --quick          # tiny and fast: checks it runs

Times are wall-clock medians over each child's repetitions (CPU seconds beside them); on a shared
machine only the ratios measured within one round mean much. The CPU's model and flags are printed
beside the numbers. Peak memory is the subprocess's peak RSS on CPU, torch's peak allocation on CUDA.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: The code before the issue-14 speed work (DiT, sampling, thread policy): the plan's baseline.
BASELINE_COMMIT = "16848c1"
RESULT = "RESULT "
OPENMP_WAIT_VARS = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")


# ---------------------------------------------------------------------------------------- helpers (child)
def _sync(device: str) -> None:
    import torch

    if device == "cuda":
        torch.cuda.synchronize()


def _peak_mb(device: str) -> float:
    import torch

    if device == "cuda":
        return torch.cuda.max_memory_allocated() / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def _timed(fn, device: str, warmup: int, reps: int) -> dict:
    """Median wall and CPU seconds of ``reps`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(reps):
        _sync(device)
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        _sync(device)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"s": statistics.median(wall), "cpu_s": statistics.median(cpu), "best_s": min(wall)}


def _count_flops(fn) -> tuple[float, float]:
    """(all FLOPs, GEMM-only FLOPs) of ``fn``: torch's counter plus the CPU flash attention it counts as 0."""
    import torch
    from torch.utils import flop_counter as fc

    aten = torch.ops.aten
    fwd, bwd = (
        aten._scaled_dot_product_flash_attention_for_cpu,
        aten._scaled_dot_product_flash_attention_for_cpu_backward,
    )
    attention = {
        fwd: lambda q, k, v, *_, out_shape=None, **__: fc.sdpa_flop_count(q, k, v),
        bwd: lambda g, q, k, v, *_, out_shape=None, **__: fc.sdpa_backward_flop_count(g, q, k, v),
    }
    with fc.FlopCounterMode(display=False, custom_mapping=attention) as counter:
        fn()
    ops = counter.get_flop_counts()["Global"]
    total = float(counter.get_total_flops())
    return total, total - float(ops.get(fwd, 0) + ops.get(bwd, 0))


def _generator_config(args) -> dict:
    cfg = {"size": args.size, "frames": 17, "height": 64, "width": 64, "first_frame_pixels": args.first_frame_pixels}
    if args.quick:
        cfg["depth"] = 2
    return cfg


def _train_step_fn(model_step, params):
    import torch

    opt = torch.optim.AdamW(params, lr=1e-4)

    def step():
        opt.zero_grad(set_to_none=True)
        loss = model_step()
        loss.backward()
        opt.step()

    return step


# ---------------------------------------------------------------------------------------- measurements (child)
def matmul_peak(args) -> dict:
    import torch

    n = args.matmul_size
    a = torch.randn(n, n, device=args.device)
    b = torch.randn(n, n, device=args.device)
    t = _timed(lambda: a @ b, args.device, 2, args.reps * 3)
    return {"matmul_n": n, "peak_gflops": 2 * n**3 / t["best_s"] / 1e9}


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

    step = _train_step_fn(loss, list(model.parameters()))
    t0 = time.perf_counter()
    step()  # the first step (a compile, when on)
    first_s = time.perf_counter() - t0
    flops, gemm_flops = _count_flops(lambda: loss().backward())
    timing = _timed(step, args.device, 1, args.reps)
    tokens = f * (h // dit.patch) * (w // dit.patch)
    return {
        "model": which,
        "compile": os.environ.get("COGROBOT_COMPILE", "off") if which == "dit-small" else "off",
        "width": width,
        "depth": depth,
        "heads": heads,
        "video_tokens": tokens,
        "text_tokens": L,
        "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
        "batch": b,
        "first_step_s": first_s,
        "step_s": timing["s"],
        "step_cpu_s": timing["cpu_s"],
        "samples_per_s": b / timing["s"],
        "gflop_per_step": flops / 1e9,
        "gflop_per_step_gemm_only": gemm_flops / 1e9,
        "gflops": flops / timing["s"] / 1e9,
        "gflops_gemm_only": gemm_flops / timing["s"] / 1e9,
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
    step = _train_step_fn(lambda: gen.loss(batch), gen.trainable_parameters())
    timing = _timed(step, d, 1, args.reps)
    return {"batch": b, "step_s": timing["s"], "samples_per_s": b / timing["s"], "peak_mb": _peak_mb(d)}


def plan_latency(args) -> dict:
    """Seconds for text-to-flow then flow-to-video (17 x 64 x 64, ``plan_steps`` DDIM steps each, batch 1).

    It uses only the generator API that the baseline commit has too, so it runs from either tree.
    """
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
    parts = {"text_to_flow_s": [], "flow_to_video_s": []}

    def plan():
        with torch.inference_mode():
            t0 = time.perf_counter()
            flow = t2f.sample(frame, text, mask, steps=args.plan_steps)
            _sync(d)
            t1 = time.perf_counter()
            video = f2v.sample(frame, text, mask, flow, steps=args.plan_steps)
            _sync(d)
            parts["text_to_flow_s"].append(t1 - t0)
            parts["flow_to_video_s"].append(time.perf_counter() - t1)
            assert video.shape == (1, 17, 3, 64, 64)

    t0 = time.perf_counter()
    plan()  # the first plan (compiles, when on)
    first_s = time.perf_counter() - t0
    timing = _timed(plan, d, 1, args.reps)
    import cogrobot

    return {
        "plan_s": timing["s"],
        "plan_cpu_s": timing["cpu_s"],
        "first_plan_s": first_s,
        "steps_each": args.plan_steps,
        **{k: statistics.median(v[2:]) for k, v in parts.items()},
        "peak_mb": _peak_mb(d),
        "source": str(Path(cogrobot.__file__).resolve().parents[1]),
    }


MEASURES = {
    "peak": matmul_peak,
    "ours": lambda a: denoiser_speed(a, "dit-small"),
    "cogvideox": lambda a: denoiser_speed(a, "cogvideox"),
    "full": full_generator_speed,
    "plan": plan_latency,
}


def _child_main(name: str, spec: dict) -> None:
    """Entry of a child process: thread policy first (before torch loads), then one measurement."""
    policy = spec.pop("_policy")
    if policy == "auto":
        from cogrobot import runtime

        runtime.prepare_environment()
    import torch

    chosen = {"policy": policy}
    if policy == "auto":
        chosen.update(runtime.configure_threads())
    elif policy != "torch":
        torch.set_num_threads(int(policy))
    chosen["threads"] = torch.get_num_threads()
    args = argparse.Namespace(**spec)
    result = MEASURES[name](args)
    result["threads"] = chosen
    print(RESULT + json.dumps(result), flush=True)


# ---------------------------------------------------------------------------------------- parent
def run_child(name: str, args, *, policy: str, src: Path | None = None, env: dict | None = None) -> dict:
    """Run one measurement in a fresh interpreter (from ``src`` when given) and return its result."""
    spec = {k: v for k, v in vars(args).items() if k not in ("out",)}
    spec["_policy"] = policy
    child_env = {k: v for k, v in os.environ.items() if k not in OPENMP_WAIT_VARS}  # each policy sets its own
    child_env.update(env or {})
    if src is not None:
        child_env["PYTHONPATH"] = os.pathsep.join([str(src), child_env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", name, "--spec", json.dumps(spec)]
    proc = subprocess.run(cmd, env=child_env, capture_output=True, text=True, cwd=str(src or ROOT))
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(RESULT):
            return json.loads(line[len(RESULT) :])
    raise RuntimeError(
        f"child {name} ({policy}, {src or 'this tree'}) failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    )


def _policy_env(policy: str) -> dict:
    """The OpenMP variables a policy runs with: torch's own (none set) or cogrobot.runtime's."""
    from cogrobot import runtime

    env: dict[str, str] = {}
    if policy != "torch":
        runtime.prepare_environment(env)
    return env


def _short(res: dict) -> str:
    keep = {k: round(v, 4) if isinstance(v, float) else v for k, v in res.items() if k not in ("source",)}
    return json.dumps(keep)


class Worktree:
    """``git worktree add`` of a commit in a temporary folder, removed on exit."""

    def __init__(self, rev: str):
        self.rev, self.path = rev, Path(tempfile.mkdtemp(prefix="gen-base-")) / "tree"

    def __enter__(self) -> Path:
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(self.path), self.rev], cwd=ROOT, check=True, capture_output=True
        )
        return self.path

    def __exit__(self, *exc) -> None:
        subprocess.run(["git", "worktree", "remove", "--force", str(self.path)], cwd=ROOT, capture_output=True)
        subprocess.run(["git", "worktree", "prune"], cwd=ROOT, capture_output=True)
        shutil.rmtree(self.path.parent, ignore_errors=True)


class Hog:
    """A busy loop pinned to the last usable core, at this process's niceness, while the block runs."""

    def __enter__(self):
        self.proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            os.sched_setaffinity(self.proc.pid, {max(os.sched_getaffinity(0))})
        except (AttributeError, OSError):
            pass
        time.sleep(0.5)
        return self

    def __exit__(self, *exc) -> None:
        self.proc.kill()
        self.proc.wait()


def _median(rows: list[dict], key: str) -> float:
    return statistics.median(r[key] for r in rows)


def _spread(values: list[float]) -> str:
    return f"{statistics.median(values):.3f} ({min(values):.3f}-{max(values):.3f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small batch, depth 2, few repetitions: checks it runs")
    ap.add_argument("--rounds", type=int, default=None, help="rounds of every measurement (default 3, quick 1)")
    ap.add_argument("--size", default="small", help="dit-small size preset (tiny, small, medium, base)")
    ap.add_argument("--batch", type=int, default=None, help="training batch (default 8, quick 2)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument(
        "--threads",
        default="auto",
        help="thread policy of the measurements: auto (cogrobot.runtime's default), torch (torch's own), or a count",
    )
    ap.add_argument("--baseline", default=BASELINE_COMMIT, help="commit whose plan is the baseline ('' to skip)")
    ap.add_argument("--busy", action="store_true", help="also measure with a CPU hog on one core (section 5)")
    ap.add_argument("--no-compile", action="store_true", help="skip the compiled measurements")
    ap.add_argument("--out", default="", help="also write the results as JSON here")
    ap.add_argument(
        "--first-frame-pixels",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="dit-small's first_frame_pixels, on in the shipped configs (--no-first-frame-pixels: as before session 4)",
    )
    ap.add_argument("--child", default="", help=argparse.SUPPRESS)
    ap.add_argument("--spec", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child_main(args.child, json.loads(args.spec))
        return
    args.batch = args.batch or (2 if args.quick else 8)
    args.rounds = args.rounds or (1 if args.quick else 3)
    args.reps = 2 if args.quick else 5
    args.matmul_size = 512 if args.quick else 2048
    args.text_dim, args.text_tokens, args.plan_steps = 384, 32, 10

    from cogrobot import runtime

    cpu = runtime.cpu_info()
    print(
        f"CPU: {cpu['model']}; flags {' '.join(cpu['flags'])}; native bf16 {cpu['native_bf16']}; "
        f"{cpu['usable_cores']} usable cores; load average {os.getloadavg()[0]:.1f}",
        flush=True,
    )
    policy = args.threads
    compiles = ["off"] if args.no_compile else ["off", "on"]
    res: dict = {"cpu": cpu, "args": {k: v for k, v in vars(args).items() if k not in ("child", "spec")}, "rounds": []}

    def measure(name, *, compile_mode="off", pol=policy, src=None):
        r = run_child(name, args, policy=pol, src=src, env={**_policy_env(pol), "COGROBOT_COMPILE": compile_mode})
        tag = name + (f" compile={compile_mode}" if name in ("ours", "plan") and src is None else "")
        tag += f" baseline {args.baseline}" if src is not None else ""
        shown = {k: v for k, v in r.items() if k != "threads"}
        print(f"  [{tag}, threads {r['threads']['threads']} ({pol})] {_short(shown)}", flush=True)
        return r

    base_ctx = Worktree(args.baseline) if args.baseline else None
    base = base_ctx.__enter__() if base_ctx else None
    try:
        for k in range(args.rounds):
            print(f"round {k + 1}/{args.rounds} (threads: {policy}; load {os.getloadavg()[0]:.1f})", flush=True)
            row = {"peak": measure("peak")}
            for mode in compiles:
                row[f"ours_{mode}"] = measure("ours", compile_mode=mode)
            row["cogvideox"] = measure("cogvideox")
            row["full"] = measure("full")
            for mode in compiles:
                row[f"plan_{mode}"] = measure("plan", compile_mode=mode)
            if base is not None:
                # the baseline at the same thread count as ours (its tree has no cogrobot.runtime)
                row["plan_baseline"] = measure("plan", pol=str(row["plan_off"]["threads"]["threads"]), src=base)
            res["rounds"].append(row)
        if args.busy:
            res["busy"] = []
            args.reps = min(args.reps, 3)  # torch's default policy is 3-10x slower here
            with Hog():
                for k in range(args.rounds):
                    print(
                        f"busy round {k + 1}/{args.rounds} (a CPU hog on core {max(os.sched_getaffinity(0))}; "
                        f"load {os.getloadavg()[0]:.1f})",
                        flush=True,
                    )
                    row = {}
                    for pol in ("torch", "auto", "1"):
                        row[f"ours_{pol}"] = measure("ours", pol=pol)
                        row[f"cogvideox_{pol}"] = measure("cogvideox", pol=pol)
                        row[f"plan_{pol}"] = measure("plan", pol=pol)
                    if base is not None:
                        row["plan_baseline_torch"] = measure("plan", pol="torch", src=base)
                    res["busy"].append(row)
    finally:
        if base_ctx:
            base_ctx.__exit__(None, None, None)
    res["summary"] = summarise(res, compiles, args)
    print("\nsummary (median over rounds, range in brackets)")
    for k, v in res["summary"].items():
        print(f"  {k:52s} {v}")
    if args.out:
        from cogrobot.io import write_json

        write_json(args.out, res)


def summarise(res: dict, compiles: list[str], args) -> dict:
    rows, s = res["rounds"], {}
    s["cpu"] = f"{res['cpu']['model']} ({' '.join(res['cpu']['flags'])})"
    s["threads"] = rows[0]["ours_off"]["threads"]["threads"]
    s["matmul_peak_gflops"] = _spread([r["peak"]["peak_gflops"] for r in rows])
    best = compiles[-1]
    for mode in compiles:
        s[f"ours_{mode}_samples_per_s"] = _spread([r[f"ours_{mode}"]["samples_per_s"] for r in rows])
    s["cogvideox_samples_per_s"] = _spread([r["cogvideox"]["samples_per_s"] for r in rows])
    for mode in compiles:
        s[f"train_ratio_ours_{mode}_over_cogvideox (target 2)"] = _spread(
            [r[f"ours_{mode}"]["samples_per_s"] / r["cogvideox"]["samples_per_s"] for r in rows]
        )
        s[f"fraction_of_peak_ours_{mode} (target 0.6)"] = _spread(
            [r[f"ours_{mode}"]["gflops"] / r["peak"]["peak_gflops"] for r in rows]
        )
        s[f"fraction_of_peak_ours_{mode}_gemm_only"] = _spread(
            [r[f"ours_{mode}"]["gflops_gemm_only"] / r["peak"]["peak_gflops"] for r in rows]
        )
    s["fraction_of_peak_cogvideox"] = _spread([r["cogvideox"]["gflops"] / r["peak"]["peak_gflops"] for r in rows])
    s["fraction_of_peak_cogvideox_gemm_only"] = _spread(
        [r["cogvideox"]["gflops_gemm_only"] / r["peak"]["peak_gflops"] for r in rows]
    )
    if "on" in compiles:
        saved = [r["ours_off"]["step_s"] - r["ours_on"]["step_s"] for r in rows]
        comp = [r["ours_on"]["first_step_s"] - r["ours_on"]["step_s"] for r in rows]
        s["compile_s (first round cold, later cached)"] = ", ".join(f"{c:.1f}" for c in comp)
        s["compile_breakeven_steps"] = ", ".join(f"{c / d:.0f}" if d > 0 else "never" for c, d in zip(comp, saved))
    s["full_step_samples_per_s"] = _spread([r["full"]["samples_per_s"] for r in rows])
    for mode in compiles:
        s[f"plan_{mode}_s (target 0.3)"] = _spread([r[f"plan_{mode}"]["plan_s"] for r in rows])
    if "plan_baseline" in rows[0]:
        s[f"plan_baseline_s ({args.baseline})"] = _spread([r["plan_baseline"]["plan_s"] for r in rows])
        for mode in compiles:
            s[f"plan_speedup_{mode}_over_baseline (target 1.5)"] = _spread(
                [r["plan_baseline"]["plan_s"] / r[f"plan_{mode}"]["plan_s"] for r in rows]
            )
    if "on" in compiles:
        comp = [r["plan_on"]["first_plan_s"] - r["plan_on"]["plan_s"] for r in rows]
        s["plan_compile_s"] = ", ".join(f"{c:.1f}" for c in comp)
    s["plan_peak_mb"] = _spread([r[f"plan_{best}"]["peak_mb"] for r in rows])
    if res.get("busy"):
        busy = res["busy"]
        for pol in ("torch", "auto", "1"):
            name = {"torch": "before (torch default)", "auto": "after (cogrobot default)", "1": "--threads 1"}[pol]
            threads = busy[0][f"ours_{pol}"]["threads"]["threads"]
            s[f"busy {name}: threads"] = threads
            s[f"busy {name}: ours step_s"] = _spread([r[f"ours_{pol}"]["step_s"] for r in busy])
            s[f"busy {name}: ours/cogvideox"] = _spread(
                [r[f"ours_{pol}"]["samples_per_s"] / r[f"cogvideox_{pol}"]["samples_per_s"] for r in busy]
            )
            s[f"busy {name}: plan_s"] = _spread([r[f"plan_{pol}"]["plan_s"] for r in busy])
        if "plan_baseline_torch" in busy[0]:
            s[f"busy baseline {args.baseline} torch default: plan_s"] = _spread(
                [r["plan_baseline_torch"]["plan_s"] for r in busy]
            )
    return s


if __name__ == "__main__":
    main()
