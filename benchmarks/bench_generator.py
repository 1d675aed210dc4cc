"""Benchmark the video generators: training speed against diffusers' CogVideoX block, matmul efficiency, plan latency.

Every measurement runs in a fresh subprocess (its own peak memory, its own thread policy, and, for
the baseline commit, its own source tree), in rounds; inside a subprocess the settings compared
take turns step by step, so a change in the machine's load hits them alike. The summary gives
medians over the rounds (range in brackets), every ratio taken within one round:

1. training samples/s of the dit-small denoiser, eager and compiled (``torch.compile``, its
   compile seconds and the steps it takes to earn them back), against diffusers'
   CogVideoXTransformer3DModel built at the same width, depth, heads, patch size, latent grid and
   text length (target: ours >= 2x), each as forward + backward + AdamW step on the latent;
2. the fraction of the matmul peak: a step's FLOPs (torch.utils.flop_counter, with attention
   counted: torch counts the CPU flash attention kernel as 0, so the GEMM-only figure is given too)
   over its median time, against the best square float32 GEMM timed in the same subprocess, between
   the steps and at the same thread count (target >= 0.6);
3. the full dit-small training step (autoencoder encodes included), for reference;
4. one plan: text-to-flow then flow-to-video, 17 frames at 64x64, 10 DDIM steps each, batch 1
   (target < 0.3 s and >= 1.5x the baseline commit's code, run from a ``git worktree`` of it at the
   same thread count; the worktree is removed at the end, on SIGTERM too), eager and compiled, with
   the autoencoder's share (3 encodes and 2 decodes of a plan, timed alone);
5. ``--busy``: our training step and the plan, eager, with a CPU hog pinned to one core (fewer
   repetitions: the first step or plan is the only warm-up, then 2), under three thread policies:
   torch's default (all cores, OpenMP's own spin-waiting: what the code did before
   cogrobot.runtime), the default now (cogrobot.runtime: bounded spinning, the cores the hog leaves
   free) and one thread (target: the default never slower than one thread).

    .venv/bin/python benchmarks/bench_generator.py --busy     # the reported numbers (3 rounds)
    .venv/bin/python benchmarks/bench_generator.py --quick    # tiny and fast: checks it runs (about 5 min)

Times are wall-clock medians over each child's repetitions, with process CPU seconds beside them:
the ``[cpu]`` lines (what the work costs in core-seconds, whatever else runs) are the steadier
figures on a shared machine, exact at one thread (with more, spin-waiting is counted too). Run it
without ``nice``: a niced run loses its cores to the machine's other work and its wall times
stretch. The CPU's model and flags and the load average are printed beside the numbers. Peak
memory is the subprocess's peak RSS on CPU, torch's peak allocation on CUDA.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import signal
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
#: The busy comparison's thread policies: torch's default, cogrobot.runtime's default, one thread.
POLICIES = ("torch", "auto", "1")
#: Set per child by its policy, never inherited: the OpenMP waits and any thread count the caller set.
POLICY_VARS = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
POLICY_VARS += ("COGROBOT_THREADS", "COGROBOT_COMPILE")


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
    return {"s": statistics.median(wall), "cpu_s": statistics.median(cpu), "best_s": min(wall), "best_cpu_s": min(cpu)}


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
def _denoisers(args):
    """Our DiT and diffusers' CogVideoX block at the same width/depth/heads/patch/grid/text, with inputs."""
    import torch
    from diffusers import CogVideoXTransformer3DModel

    from cogrobot.registry import get_registry

    torch.manual_seed(0)
    reg = get_registry()
    gen = reg.build("generator", "dit-small", _generator_config(args), text_dim=args.text_dim).to(args.device)
    dit = gen.dit.train()
    c, f, h, w = gen.latent_shape
    cin, b, L = dit.in_channels, args.batch, args.text_tokens
    width, depth, heads = dit.x_embed.out_features, len(dit.blocks), dit.blocks[0].heads
    cog = CogVideoXTransformer3DModel(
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
    cog = cog.to(args.device).train()
    x = torch.randn(b, cin, f, h, w, device=args.device)
    target = torch.randn(b, c, f, h, w, device=args.device)
    text = torch.randn(b, L, args.text_dim, device=args.device)
    mask = torch.ones(b, L, dtype=torch.bool, device=args.device)
    t = torch.randint(0, 1000, (b,), device=args.device)
    xb, tb = x.transpose(1, 2).contiguous(), target.transpose(1, 2).contiguous()  # (B, F', C, h, w)
    mse = torch.nn.functional.mse_loss
    losses = {
        "ours": lambda: mse(dit(x, t, text, mask), target),
        "cogvideox": lambda: mse(cog(xb, text, t, return_dict=False)[0], tb),
    }
    models = {"ours": dit, "cogvideox": cog}
    info = {"width": width, "depth": depth, "heads": heads, "video_tokens": f * (h // dit.patch) * (w // dit.patch)}
    return models, losses, {**info, "text_tokens": L, "batch": b}


def train_speed(args) -> dict:
    """One training step (forward + backward + AdamW) of each denoiser on latents, and the matmul peak.

    Ours eager, ours compiled (COGROBOT_COMPILE toggled per step: the model reads it on every call)
    and CogVideoX take turns, ``reps`` steps each after a warm-up, with three square float32 GEMMs
    after every turn (the peak: the best of them), so a change in the machine's load hits all alike;
    the first compiled step's extra seconds are the compile. FLOPs are counted once per model, eager
    (compiling changes the kernels, not the arithmetic).
    """
    import torch

    from cogrobot import runtime

    models, losses, info = _denoisers(args)
    modes = [f"ours_{m}" for m in args.modes] + (["cogvideox"] if args.compare else [])
    steps = {name: _train_step_fn(losses[name], list(models[name].parameters())) for name in models}
    n = args.matmul_size
    ga, gb = torch.randn(n, n, device=args.device), torch.randn(n, n, device=args.device)

    def run(mode):
        name, _, compile_mode = mode.partition("_")
        os.environ["COGROBOT_COMPILE"] = compile_mode or "off"
        if name == "gemm":
            ga @ gb
        else:
            steps[name]()

    out = {m: {"wall": [], "cpu": []} for m in [*modes, "gemm"]}

    def clocked(mode):
        _sync(args.device)
        t0, c0 = time.perf_counter(), time.process_time()
        run(mode)
        _sync(args.device)
        out[mode]["wall"].append(time.perf_counter() - t0)
        out[mode]["cpu"].append(time.process_time() - c0)

    first = {}
    for m in modes:  # warm-up; the compiled one compiles here
        t0 = time.perf_counter()
        run(m)
        first[m] = time.perf_counter() - t0
    for m in [*modes, "gemm", "gemm"] if args.warmup else ["gemm"]:
        run(m)
    for _ in range(args.reps):
        for m in modes:
            clocked(m)
            for _ in range(3):
                clocked("gemm")
    os.environ["COGROBOT_COMPILE"] = "off"
    counted = {}
    if args.count_flops:
        for name in {m.split("_")[0] for m in modes}:
            counted[name] = _count_flops(lambda n=name: losses[n]().backward())
    flop = 2 * n**3
    peak = {
        "matmul_n": n,
        "peak_gflops": flop / min(out["gemm"]["wall"]) / 1e9,
        "peak_gflops_per_core": flop / min(out["gemm"]["cpu"]) / 1e9,
    }
    res = {**info, "peak": peak, "compile_failed": runtime.compile_failure()}
    for m in modes:
        name = m.split("_")[0]
        wall, cpu = statistics.median(out[m]["wall"]), statistics.median(out[m]["cpu"])
        res[m] = {
            "params_m": sum(p.numel() for p in models[name].parameters()) / 1e6,
            "first_step_s": first[m],
            "step_s": wall,
            "step_cpu_s": cpu,
            "samples_per_s": args.batch / wall,
            "samples_per_cpu_s": args.batch / cpu,
        }
        if name in counted:
            flops, gemm = counted[name]
            res[m].update(
                gflop_per_step=flops / 1e9,
                gflop_per_step_gemm_only=gemm / 1e9,
                gflops=flops / wall / 1e9,
                gflops_gemm_only=gemm / wall / 1e9,
                gflops_per_core=flops / cpu / 1e9,
                gflops_per_core_gemm_only=gemm / cpu / 1e9,
            )
    res["peak_mb"] = _peak_mb(args.device)
    return res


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
    The autoencoder's share is timed alone: a plan encodes 3 videos (each model's first-frame
    condition, the flow) and decodes 2 (the flow, the video).
    """
    import torch

    import cogrobot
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
    modes = args.modes  # "off", "on": the baseline tree knows neither and runs its own code
    out = {m: {"wall": [], "cpu": [], "t2f": []} for m in modes}
    threads_seen = set()

    def plan(mode, record=True):
        os.environ["COGROBOT_COMPILE"] = mode
        with torch.inference_mode():
            _sync(d)
            t0, c0 = time.perf_counter(), time.process_time()
            flow = t2f.sample(frame, text, mask, steps=args.plan_steps)
            _sync(d)
            t1 = time.perf_counter()
            video = f2v.sample(frame, text, mask, flow, steps=args.plan_steps)
            _sync(d)
            assert video.shape == (1, 17, 3, 64, 64)
            if record:
                out[mode]["wall"].append(time.perf_counter() - t0)
                out[mode]["cpu"].append(time.process_time() - c0)
                out[mode]["t2f"].append(t1 - t0)
                threads_seen.add(torch.get_num_threads())  # an "auto" count may follow the load

    first = {}
    for m in modes:  # the first plan (the compiled one compiles two graphs here)
        t0 = time.perf_counter()
        plan(m, record=False)
        first[m] = time.perf_counter() - t0
    for m in modes if args.warmup else []:
        plan(m, record=False)
    for _ in range(args.reps):
        for m in modes:
            plan(m)
    os.environ["COGROBOT_COMPILE"] = "off"
    with torch.inference_mode():
        clip = torch.rand(1, 17, 3, 64, 64, device=d) * 2 - 1
        latent = f2v.encode(clip)
        enc = _timed(lambda: f2v.encode(clip), d, 1, args.reps)
        dec = _timed(lambda: f2v.decode(latent), d, 1, args.reps)
    res = {
        "steps_each": args.plan_steps,
        "peak_mb": _peak_mb(d),
        "source": str(Path(cogrobot.__file__).resolve().parents[1]),
        "threads_seen": sorted(threads_seen),
        "autoencoder_s": 3 * enc["s"] + 2 * dec["s"],
        "autoencoder_cpu_s": 3 * enc["cpu_s"] + 2 * dec["cpu_s"],
    }
    for m in modes:
        res[m] = {
            "plan_s": statistics.median(out[m]["wall"]),
            "plan_cpu_s": statistics.median(out[m]["cpu"]),
            "text_to_flow_s": statistics.median(out[m]["t2f"]),
            "first_plan_s": first[m],
        }
    return res


MEASURES = {"train": train_speed, "full": full_generator_speed, "plan": plan_latency}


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
    os.environ["COGROBOT_COMPILE"] = "off"  # the measurements that compare compiling set it themselves
    result = MEASURES[name](args)
    result["threads"] = chosen
    print(RESULT + json.dumps(result), flush=True)


# ---------------------------------------------------------------------------------------- parent
def run_child(name: str, args, *, policy: str, src: Path | None = None, env: dict | None = None) -> dict:
    """Run one measurement in a fresh interpreter (from ``src`` when given) and return its result."""
    spec = {k: v for k, v in vars(args).items() if k not in ("out",)}
    spec["_policy"] = policy
    child_env = {k: v for k, v in os.environ.items() if k not in POLICY_VARS}  # each policy sets its own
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
    def rounded(v):
        if isinstance(v, dict):
            return {k: rounded(x) for k, x in v.items() if k != "source"}
        return round(v, 4) if isinstance(v, float) else v

    return json.dumps(rounded(res))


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
        self.core = None
        try:
            self.core = max(os.sched_getaffinity(0))
            os.sched_setaffinity(self.proc.pid, {self.core})
        except (AttributeError, OSError):
            pass
        time.sleep(0.5)
        return self

    def __exit__(self, *exc) -> None:
        self.proc.kill()
        self.proc.wait()


def _exit_on_signal(signum, _frame) -> None:
    raise SystemExit(128 + signum)


def _spread(values: list[float]) -> str:
    return f"{statistics.median(values):.3f} ({min(values):.3f}-{max(values):.3f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small batch, depth 2, few repetitions: checks it runs")
    ap.add_argument(
        "--rounds", type=int, default=None, help="rounds of sections 1-4 (default 3, quick 1; 0: --busy alone)"
    )
    ap.add_argument(
        "--reps", type=int, default=None, help="timed repetitions per child and setting (default 6, quick 2)"
    )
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
    ap.add_argument("--busy-rounds", type=int, default=None, help="rounds of the busy comparison (default --rounds)")
    ap.add_argument(
        "--busy-baseline", action="store_true", help="busy: also the baseline commit's plan at torch's default threads"
    )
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
    args.rounds = (1 if args.quick else 3) if args.rounds is None else args.rounds
    args.reps = args.reps or (2 if args.quick else 6)
    args.busy_rounds = args.busy_rounds or args.rounds or 1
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
    res: dict = {"cpu": cpu, "args": {k: v for k, v in vars(args).items() if k not in ("child", "spec")}, "rounds": []}

    def measure(name, *, pol=policy, src=None, compiled=not args.no_compile, busy=False):
        args.modes = ["off", "on"] if compiled and src is None else ["off"]
        # busy: our model alone, no FLOP count, the first step or plan the only warm-up
        args.count_flops = args.compare = args.warmup = not busy
        # the baseline runs as its code did: torch's OpenMP waits, only the thread count set
        r = run_child(name, args, policy=pol, src=src, env={} if src is not None else _policy_env(pol))
        if "source" in r and Path(r["source"]).resolve() != Path(src or ROOT).resolve():
            raise RuntimeError(f"child {name} imported cogrobot from {r['source']}, not {src or ROOT}")
        label = f"{name} baseline {args.baseline}" if src is not None else name
        shown = {k: v for k, v in r.items() if k != "threads"}
        print(f"  [{label}, threads {r['threads']['threads']} ({pol})] {_short(shown)}", flush=True)
        return r

    # SIGTERM / SIGHUP end the run through the finally below: the worktree and the hog go too
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _exit_on_signal)
    needs_base = args.baseline and (args.rounds or (args.busy and args.busy_baseline))
    base_ctx = Worktree(args.baseline) if needs_base else None
    # a fresh Inductor cache: round 1 compiles cold, later rounds find the graphs cached (as a second run would)
    cache = tempfile.mkdtemp(prefix="bench-inductor-")
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = cache
    try:
        base = base_ctx.__enter__() if base_ctx else None
        for k in range(args.rounds):
            print(f"round {k + 1}/{args.rounds} (threads: {policy}; load {os.getloadavg()[0]:.1f})", flush=True)
            row = {"train": measure("train"), "full": measure("full"), "plan": measure("plan")}
            if base is not None:  # at the same thread count as ours (its tree has no cogrobot.runtime)
                row["plan_baseline"] = measure("plan", pol=str(row["plan"]["threads"]["threads"]), src=base)
            res["rounds"].append(row)
        if args.busy:
            res["busy"] = []
            args.reps = min(args.reps, 2)  # torch's default policy is 3-10x slower here
            with Hog() as hog:
                for k in range(args.busy_rounds):
                    print(
                        f"busy round {k + 1}/{args.busy_rounds} (a CPU hog on core {hog.core}; "
                        f"load {os.getloadavg()[0]:.1f})",
                        flush=True,
                    )
                    row = {}
                    for pol in POLICIES[k % 3 :] + POLICIES[: k % 3]:  # each round starts with another one
                        row[f"train_{pol}"] = measure("train", pol=pol, compiled=False, busy=True)
                        row[f"plan_{pol}"] = measure("plan", pol=pol, compiled=False, busy=True)
                    if base is not None and args.busy_baseline:
                        row["plan_baseline_torch"] = measure("plan", pol="torch", src=base, busy=True)
                    res["busy"].append(row)
    finally:
        if base_ctx:
            base_ctx.__exit__(None, None, None)
        shutil.rmtree(cache, ignore_errors=True)
    from cogrobot.io import write_json

    if args.out:  # the raw results first: a summary that fails loses nothing
        write_json(args.out, res)
    res["summary"] = summarise(res, args)
    print("\nsummary (median over rounds, range in brackets; ratios taken within each round)")
    for k, v in res["summary"].items():
        print(f"  {k:80s} {v}")
    if args.out:
        write_json(args.out, res)


def _worst(values: list[float]) -> str:
    return f"{_spread(values)}, worst {max(values):.3f}"


def _summarise_rounds(rows: list[dict], args) -> dict:
    s: dict = {}
    compiles = ["off"] if args.no_compile else ["off", "on"]
    s["threads per round (train, full, plan)"] = ", ".join(
        f"{r['train']['threads']['threads']}/{r['full']['threads']['threads']}/{r['plan']['threads']['threads']}"
        for r in rows
    )
    s["compile failed"] = rows[0]["train"]["compile_failed"]
    s["matmul peak GFLOP/s, same child as train (wall; per core-second)"] = (
        f"{_spread([r['train']['peak']['peak_gflops'] for r in rows])}; "
        f"{_spread([r['train']['peak']['peak_gflops_per_core'] for r in rows])}"
    )
    s["GFLOP per step: ours, cogvideox (GEMM-only)"] = ", ".join(
        f"{rows[0]['train'][m]['gflop_per_step']:.1f} ({rows[0]['train'][m]['gflop_per_step_gemm_only']:.1f})"
        for m in ("ours_off", "cogvideox")
    )
    for clock, key, peak_key, flops_key in (
        ("wall", "samples_per_s", "peak_gflops", "gflops"),
        ("cpu", "samples_per_cpu_s", "peak_gflops_per_core", "gflops_per_core"),
    ):
        for m in [f"ours_{c}" for c in compiles] + ["cogvideox"]:
            s[f"[{clock}] {m} samples/s"] = _spread([r["train"][m][key] for r in rows])
            frac = [r["train"][m][flops_key] / r["train"]["peak"][peak_key] for r in rows]
            gemm = [r["train"][m][flops_key + "_gemm_only"] / r["train"]["peak"][peak_key] for r in rows]
            s[f"[{clock}] {m} fraction of peak (target 0.6); GEMM-only"] = f"{_spread(frac)}; {_spread(gemm)}"
        for m in compiles:
            s[f"[{clock}] ours_{m} / cogvideox (target 2)"] = _spread(
                [r["train"][f"ours_{m}"][key] / r["train"]["cogvideox"][key] for r in rows]
            )
    if "on" in compiles:
        s["[cpu] compiled / eager speed-up"] = _spread(
            [r["train"]["ours_off"]["step_cpu_s"] / r["train"]["ours_on"]["step_cpu_s"] for r in rows]
        )
        comp = [r["train"]["ours_on"]["first_step_s"] - r["train"]["ours_on"]["step_s"] for r in rows]
        saved = [r["train"]["ours_off"]["step_s"] - r["train"]["ours_on"]["step_s"] for r in rows]
        s["train compile s (round 1 cold cache, then warm)"] = ", ".join(f"{c:.1f}" for c in comp)
        s["train compile break-even steps"] = ", ".join(
            f"{c / d:.0f}" if d > 0 else "never" for c, d in zip(comp, saved)
        )
    s["[wall] full training step samples/s"] = _spread([r["full"]["samples_per_s"] for r in rows])
    for clock, key, ae in (("wall", "plan_s", "autoencoder_s"), ("cpu", "plan_cpu_s", "autoencoder_cpu_s")):
        for m in compiles:
            s[f"[{clock}] plan {m} s (target 0.3)"] = _spread([r["plan"][m][key] for r in rows])
        s[f"[{clock}] plan: autoencoder s (3 encodes + 2 decodes)"] = _spread([r["plan"][ae] for r in rows])
        if "plan_baseline" in rows[0]:
            s[f"[{clock}] plan baseline {args.baseline} s"] = _spread([r["plan_baseline"]["off"][key] for r in rows])
            s[f"[{clock}] plan baseline: autoencoder s"] = _spread([r["plan_baseline"][ae] for r in rows])
            for m in compiles:
                s[f"[{clock}] plan speed-up {m} over baseline (target 1.5)"] = _spread(
                    [r["plan_baseline"]["off"][key] / r["plan"][m][key] for r in rows]
                )
    s["plan threads seen (ours; baseline)"] = ", ".join(
        f"{r['plan']['threads_seen']}; {r['plan_baseline']['threads_seen'] if 'plan_baseline' in r else '-'}"
        for r in rows
    )
    if "on" in compiles:
        s["plan compile s"] = ", ".join(
            f"{r['plan']['on']['first_plan_s'] - r['plan']['on']['plan_s']:.1f}" for r in rows
        )
    s["plan peak MB"] = _spread([r["plan"]["peak_mb"] for r in rows])
    return s


def summarise(res: dict, args) -> dict:
    rows, s = res["rounds"], {}
    s["cpu"] = f"{res['cpu']['model']} ({' '.join(res['cpu']['flags'])}); native bf16 {res['cpu']['native_bf16']}"
    if rows:
        s.update(_summarise_rounds(rows, args))
    if res.get("busy"):
        busy = res["busy"]
        names = {"torch": "before (torch default)", "auto": "now (cogrobot default)", "1": "--threads 1"}
        for pol, name in names.items():
            s[f"busy {name}: threads per round"] = ", ".join(str(r[f"train_{pol}"]["threads"]["threads"]) for r in busy)
            for clock, key in (("wall", "step_s"), ("cpu", "step_cpu_s")):
                s[f"busy [{clock}] {name}: ours step s"] = _spread([r[f"train_{pol}"]["ours_off"][key] for r in busy])
            for clock, key in (("wall", "plan_s"), ("cpu", "plan_cpu_s")):
                s[f"busy [{clock}] {name}: plan s"] = _spread([r[f"plan_{pol}"]["off"][key] for r in busy])
        for pol in ("torch", "auto"):
            for clock, step, plan in (("wall", "step_s", "plan_s"), ("cpu", "step_cpu_s", "plan_cpu_s")):
                s[f"busy [{clock}] {names[pol]} / one thread, train step time (<= 1 wanted)"] = _worst(
                    [r[f"train_{pol}"]["ours_off"][step] / r["train_1"]["ours_off"][step] for r in busy]
                )
                s[f"busy [{clock}] {names[pol]} / one thread, plan time (<= 1 wanted)"] = _worst(
                    [r[f"plan_{pol}"]["off"][plan] / r["plan_1"]["off"][plan] for r in busy]
                )
        if "plan_baseline_torch" in busy[0]:
            s[f"busy [wall] baseline {args.baseline}, torch default: plan s"] = _spread(
                [r["plan_baseline_torch"]["off"]["plan_s"] for r in busy]
            )
            s[f"busy [wall] plan speed-up now (cogrobot default) over baseline {args.baseline}"] = _spread(
                [r["plan_baseline_torch"]["off"]["plan_s"] / r["plan_auto"]["off"]["plan_s"] for r in busy]
            )
    return s


if __name__ == "__main__":
    main()
