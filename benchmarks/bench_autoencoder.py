"""Benchmark dit-small's autoencoder against the previous one (commit BASELINE_COMMIT), in the same run.

1. Training speed: forward + backward + AdamW at batch 8 on 17x64x64 clips (RGB clips and flow
   videos of the prepared data, as ``cogrobot train autoencoder`` trains), old and new alternating
   in rounds, each measurement a fresh process; samples/s from process CPU time and from wall time.
2. Latency: encode and decode of one clip (eval mode, no gradients).
3. Reconstruction: old and new trained on the same clips in the same order with the trainer's
   settings for the autoencoder task (lr, warm-up, weight decay, betas, clipping), for each seed;
   validation PSNR of the RGB clips and of the flow videos (a) at equal steps (``--steps``) and
   (b) at equal CPU time: the new one trains on until its training CPU time reaches the old one's.

Both autoencoders are built at dit-small's ``small`` preset (autoencoder_channels 16, latent 4,
spatial compression 4); the old one is that commit's ``cogrobot/models/autoencoder.py`` (``git
show``), the new one this tree's. One torch thread per process; times are process CPU seconds, which a
shared machine disturbs less than wall time (both are reported). The numbers in docs/models.md
(53 min on a loaded 2-CPU machine; the defaults, 5 rounds and 300 steps, take about 2.5x as long):

    nice .venv/bin/python benchmarks/bench_autoencoder.py --rounds 3 --steps 100 --eval-every 25 --seeds 0,1
    nice .venv/bin/python benchmarks/bench_autoencoder.py --quick    # a few steps: checks it runs

Without ``--data`` it first makes the dataset (12 aloha transfer-cube demos, ``cogrobot sim demos``
then ``cogrobot data prepare``) in ``runs/bench/ae-data`` and reuses it afterwards.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: The commit whose autoencoder is the baseline (the last one with the format-1 architecture).
BASELINE_COMMIT = "74aef66"
RESULT = "RESULT "
KINDS = ("video", "flow_video")


def cpu_model() -> dict:
    model, flags = "unknown", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model == "unknown":
                model = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
                break
    except OSError:
        pass
    wanted = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16")
    return {"model": model, "flags": [f for f in wanted if f in flags], "cpus": os.cpu_count()}


# ---------------------------------------------------------------------------------------- children
def _build(which: str, baseline_file: str):
    """The autoencoder ``which`` ('old' or 'new') at dit-small's small preset."""
    from cogrobot.models.dit import PRESETS

    if which == "new":
        from cogrobot.models.autoencoder import CausalVideoAutoencoder
    else:
        import importlib.util

        spec = importlib.util.spec_from_file_location("baseline_autoencoder", baseline_file)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        CausalVideoAutoencoder = module.CausalVideoAutoencoder
    return CausalVideoAutoencoder(latent_channels=4, channels=PRESETS["small"][3], spatial_compression=4)


def _clips(data: str, split: str):
    """uint8 (N, F, 3, H, W) arrays of the split's RGB clips and flow videos (memory-mapped)."""
    import numpy as np

    return {k: np.load(Path(data) / f"{split}_{k}.npy", mmap_mode="r") for k in KINDS}


def _as_video(u8):
    import torch

    return torch.from_numpy(u8.copy()).float().div_(127.5).sub_(1.0)


def _optimiser(model):
    import torch

    from cogrobot.config.train import TrainConfig
    from cogrobot.train.loop import param_groups, warmup_lambda

    cfg = TrainConfig().for_task("autoencoder")
    groups = param_groups(model, cfg.weight_decay)  # fused, as the Trainer's
    opt = torch.optim.AdamW(groups, lr=cfg.lr, betas=tuple(cfg.betas), fused=True)
    return opt, torch.optim.lr_scheduler.LambdaLR(opt, warmup_lambda(cfg.warmup_steps)), cfg.grad_clip


def child_speed(spec: dict) -> dict:
    """Median seconds of a training step at ``batch``, and of encoding / decoding one clip."""
    import torch

    torch.manual_seed(0)
    model = _build(spec["which"], spec["baseline_file"]).train()
    opt, _, clip = _optimiser(model)
    train = _clips(spec["data"], "train")
    n = len(train["video"])
    half = spec["batch"] // 2
    x = torch.cat([_as_video(train["video"][:half]), _as_video(train["flow_video"][n - half :])])

    def step():
        loss = model.loss(x)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
        opt.step()

    def timed(fn, reps):
        fn()
        cpu, wall = [], []
        for _ in range(reps):
            c, w = time.process_time(), time.perf_counter()
            fn()
            cpu.append(time.process_time() - c)
            wall.append(time.perf_counter() - w)
        return statistics.median(cpu), statistics.median(wall)

    out = {}
    out["step_cpu_s"], out["step_wall_s"] = timed(step, spec["reps"])
    model.eval()
    one = x[:1]
    with torch.no_grad():
        latent = model.encode(one)
        out["encode_cpu_s"], out["encode_wall_s"] = timed(lambda: model.encode(one), 3 * spec["reps"])
        out["decode_cpu_s"], out["decode_wall_s"] = timed(lambda: model.decode(latent), 3 * spec["reps"])
    out["parameters"] = sum(p.numel() for p in model.parameters())
    return out


def child_train(spec: dict) -> dict:
    """Train ``which`` for ``steps`` (or until ``cpu_budget`` training CPU seconds); PSNR at each eval step."""
    import torch

    from cogrobot.eval.metrics import psnr_per_clip
    from cogrobot.train.data import epoch_order
    from cogrobot.train.loop import seed_step

    torch.manual_seed(spec["seed"])
    model = _build(spec["which"], spec["baseline_file"]).train()
    opt, sched, clip = _optimiser(model)
    train, val = _clips(spec["data"], "train"), _clips(spec["data"], "val")
    n, batch = len(train["video"]), spec["batch"]

    def sample(i):  # item i < n: RGB clip i; n + i: flow video i (cogrobot.train.tasks.ClipsAndFlows)
        return train["video"][i] if i < n else train["flow_video"][i - n]

    def evaluate() -> dict:
        model.eval()
        res = {}
        with torch.no_grad():
            for kind in KINDS:
                clips, scores = val[kind][: spec["val_clips"] or None], []
                for i in range(0, len(clips), 8):
                    target = _as_video(clips[i : i + 8])
                    recon = model.decode(model.encode(target)).clamp(-1, 1)
                    scores.append(psnr_per_clip((recon + 1) / 2, (target + 1) / 2))
                res[f"psnr_{kind}"] = torch.cat(scores).mean().item()
        model.train()
        return res

    import numpy as np

    per_epoch = (2 * n) // batch
    cpu = wall = 0.0
    curve, step = [], 0
    budget = spec.get("cpu_budget")
    while step < spec["steps"] or (budget is not None and cpu < budget):
        epoch, pos = divmod(step, per_epoch)
        if pos == 0:
            order = epoch_order(2 * n, spec["seed"], epoch)
        x = _as_video(np.stack([sample(i) for i in order[pos * batch : (pos + 1) * batch]]))
        seed_step(spec["seed"], step, 0)
        c, w = time.process_time(), time.perf_counter()
        loss = model.loss(x)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
        opt.step()
        sched.step()
        cpu += time.process_time() - c
        wall += time.perf_counter() - w
        step += 1
        done = step >= spec["steps"] and (budget is None or cpu >= budget)
        if step % spec["eval_every"] == 0 or step == spec["steps"] or done:
            curve.append({"step": step, "cpu_s": cpu, "wall_s": wall, "loss": loss.item(), **evaluate()})
    return {"which": spec["which"], "seed": spec["seed"], "curve": curve}


CHILDREN = {"speed": child_speed, "train": child_train}


def run_child(name: str, spec: dict) -> dict:
    """One measurement in a fresh interpreter with one torch thread."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", name, "--spec", json.dumps(spec)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=str(ROOT))
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(RESULT):
            return json.loads(line[len(RESULT) :])
    raise RuntimeError(f"child {name} {spec.get('which')} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")


# ---------------------------------------------------------------------------------------- parent
def make_dataset(folder: Path, episodes: int) -> None:
    """12 scripted aloha transfer-cube demos, prepared as ``cogrobot data prepare`` does (the defaults)."""
    from cogrobot.cli import main

    demos = folder.with_name(folder.name + "-demos")
    if not demos.is_dir():
        args = ["sim", "demos", "--sim", "aloha", "--task", "transfer-cube", "--episodes", str(episodes)]
        main([*args, "--out", str(demos)], standalone_mode=False)
    main(["data", "prepare", str(demos), "--out", str(folder)], standalone_mode=False)


def export_clips(data: Path, out: Path) -> dict:
    """The prepared split's clips as uint8 .npy files in ``out`` (what the children read); counts."""
    import numpy as np
    import torch

    from cogrobot.data.dataset import PreparedDataset

    counts = {}
    for split in ("train", "val"):
        clips = PreparedDataset(data, split)
        counts[split] = len(clips)
        for kind in KINDS:
            u8 = [((clips[i][kind] + 1) * 127.5).round().clamp(0, 255).to(torch.uint8) for i in range(len(clips))]
            np.save(out / f"{split}_{kind}.npy", torch.stack(u8).numpy())
    return counts


def _at_cpu(curve: list[dict], budget: float) -> dict:
    """The first evaluation at or after ``budget`` CPU seconds (the last one if none is)."""
    return next((p for p in curve if p["cpu_s"] >= budget), curve[-1])


def _at_step(curve: list[dict], step: int) -> dict:
    return next(p for p in curve if p["step"] == step)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="", help="a prepared dataset (default: make one in runs/bench/ae-data)")
    ap.add_argument("--episodes", type=int, default=12, help="demos to simulate when making the dataset")
    ap.add_argument("--rounds", type=int, default=None, help="speed rounds, old and new each (default 5, quick 1)")
    ap.add_argument("--reps", type=int, default=None, help="timed training steps per speed measurement (default 5)")
    ap.add_argument("--batch", type=int, default=8, help="training batch")
    ap.add_argument("--steps", type=int, default=None, help="training steps at equal steps (default 300, quick 4)")
    ap.add_argument("--eval-every", type=int, default=None, help="evaluate every N steps (default 50)")
    ap.add_argument("--val-clips", type=int, default=None, help="validation clips scored (default all, quick 8)")
    ap.add_argument("--seeds", default="0,1", help="comma-separated seeds of the reconstruction runs")
    ap.add_argument("--jobs", type=int, default=2, help="training runs side by side (one thread each)")
    ap.add_argument("--baseline", default=BASELINE_COMMIT, help="commit whose autoencoder is the baseline")
    ap.add_argument("--no-recon", action="store_true", help="only the speed and latency sections")
    ap.add_argument("--quick", action="store_true", help="one round, a few steps: checks that it runs")
    ap.add_argument("--out", default="", help="also write the results as JSON here")
    ap.add_argument("--child", default="", help=argparse.SUPPRESS)
    ap.add_argument("--spec", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        import torch

        torch.set_num_threads(1)
        print(RESULT + json.dumps(CHILDREN[args.child](json.loads(args.spec))), flush=True)
        return
    rounds = args.rounds or (1 if args.quick else 5)
    reps = args.reps or (2 if args.quick else 5)
    steps = args.steps or (4 if args.quick else 300)
    eval_every = args.eval_every or (2 if args.quick else 50)
    seeds = [int(s) for s in args.seeds.split(",")][: 1 if args.quick else None]

    import torch

    machine = {**cpu_model(), "torch": torch.__version__, "threads_per_process": 1}
    print(f"CPU: {machine['model']} ({machine['cpus']} logical CPUs; flags {' '.join(machine['flags'])})")
    print(f"torch {machine['torch']}, one thread per process; baseline: autoencoder of commit {args.baseline}")
    data = Path(args.data) if args.data else ROOT / "runs" / "bench" / "ae-data"
    if not (data / "manifest.json").is_file():
        if args.data:
            raise SystemExit(f"{data}: not a prepared dataset")
        print(f"making the dataset in {data} ...", flush=True)
        make_dataset(data, args.episodes)
    results: dict = {"machine": machine, "baseline_commit": args.baseline, "data": str(data)}
    with tempfile.TemporaryDirectory(prefix="bench-ae-") as tmp:
        baseline_file = Path(tmp) / "baseline_autoencoder.py"
        show = subprocess.run(
            ["git", "show", f"{args.baseline}:cogrobot/models/autoencoder.py"], cwd=ROOT, capture_output=True, text=True
        )
        if show.returncode:
            raise SystemExit(f"git show {args.baseline}: {show.stderr.strip()} (the baseline needs the git history)")
        baseline_file.write_text(show.stdout)
        results["clips"] = export_clips(data, Path(tmp))
        print(f"clips: {results['clips']} (each an RGB clip and a flow video)", flush=True)
        common = {"data": tmp, "baseline_file": str(baseline_file), "batch": args.batch}

        # ---------------------------------------------------------------- 1-2. speed and latency
        rows = []
        for r in range(rounds):
            order = ("old", "new") if r % 2 == 0 else ("new", "old")
            got = {w: run_child("speed", {**common, "which": w, "reps": reps}) for w in order}
            row = {"round": r, "old": got["old"], "new": got["new"]}
            row["ratio_cpu"] = got["old"]["step_cpu_s"] / got["new"]["step_cpu_s"]
            row["ratio_wall"] = got["old"]["step_wall_s"] / got["new"]["step_wall_s"]
            rows.append(row)
            print(
                f"round {r}: training samples/s old {args.batch / got['old']['step_cpu_s']:.2f}, "
                f"new {args.batch / got['new']['step_cpu_s']:.2f} (CPU time), x{row['ratio_cpu']:.2f} "
                f"(wall x{row['ratio_wall']:.2f})",
                flush=True,
            )
        med = statistics.median
        speed = {"rounds": rows}
        for w in ("old", "new"):
            speed[w] = {k: med(r[w][k] for r in rows) for k in rows[0][w] if k != "parameters"}
            speed[w]["samples_per_s_cpu"] = args.batch / speed[w]["step_cpu_s"]
            speed[w]["samples_per_s_wall"] = args.batch / speed[w]["step_wall_s"]
            speed[w]["parameters"] = rows[0][w]["parameters"]
        speed["ratio_cpu"] = med(r["ratio_cpu"] for r in rows)
        speed["ratio_wall"] = med(r["ratio_wall"] for r in rows)
        results["speed"] = speed
        print(f"\ntraining, batch {args.batch}, median of {rounds} rounds (ratio: median of the per-round ratios)")
        print(
            "| autoencoder | parameters | samples/s (CPU time) | samples/s (wall) | encode a clip (ms) | decode (ms) |"
        )
        print("|---|---|---|---|---|---|")
        for w, label in (("old", f"old ({args.baseline})"), ("new", "new")):
            s = speed[w]
            print(
                f"| {label} | {s['parameters']:,} | {s['samples_per_s_cpu']:.2f} | {s['samples_per_s_wall']:.2f} | "
                f"{1000 * s['encode_cpu_s']:.0f} | {1000 * s['decode_cpu_s']:.0f} |"
            )
        print(
            f"| ratio new/old | | x{speed['ratio_cpu']:.2f} | x{speed['ratio_wall']:.2f} | "
            f"x{speed['old']['encode_cpu_s'] / speed['new']['encode_cpu_s']:.2f} | "
            f"x{speed['old']['decode_cpu_s'] / speed['new']['decode_cpu_s']:.2f} |",
            flush=True,
        )

        # ---------------------------------------------------------------- 3. reconstruction
        if not args.no_recon:
            val_clips = args.val_clips or (8 if args.quick else 0)
            train_spec = {**common, "steps": steps, "eval_every": eval_every, "val_clips": val_clips}

            def train(which, seed, budget=None):
                return run_child("train", {**train_spec, "which": which, "seed": seed, "cpu_budget": budget})

            with ThreadPoolExecutor(args.jobs) as pool:  # the old ones first: their CPU time is the new ones' budget
                old = list(pool.map(lambda seed: train("old", seed), seeds))
                budgets = [run["curve"][-1]["cpu_s"] for run in old]
                new = list(pool.map(lambda sb: train("new", *sb), zip(seeds, budgets)))
            table = []
            for seed, o, n_ in zip(seeds, old, new):
                end_old = o["curve"][-1]
                table.append(
                    {
                        "seed": seed,
                        "old": end_old,
                        "new_equal_steps": _at_step(n_["curve"], steps),
                        "new_equal_cpu": _at_cpu(n_["curve"], end_old["cpu_s"]),
                    }
                )
            results["reconstruction"] = {"steps": steps, "runs": {"old": old, "new": new}, "table": table}
            scored = min(val_clips or results["clips"]["val"], results["clips"]["val"])
            print(
                f"\nvalidation PSNR (dB; RGB clips / flow videos, {scored} val clips each), "
                f"old at {steps} steps vs new at the same steps and at the old one's training CPU time"
            )
            print(
                "| seed | old: steps, CPU s | old PSNR rgb / flow | new, equal steps: CPU s | new PSNR rgb / flow "
                "| new, equal CPU time: steps, CPU s | new PSNR rgb / flow |"
            )
            print("|---|---|---|---|---|---|---|")
            for row in table:
                o, e, c = row["old"], row["new_equal_steps"], row["new_equal_cpu"]
                psnr = [f"{p['psnr_video']:.2f} / {p['psnr_flow_video']:.2f}" for p in (o, e, c)]
                print(
                    f"| {row['seed']} | {o['step']}, {o['cpu_s']:.0f} | {psnr[0]} | {e['cpu_s']:.0f} | {psnr[1]} "
                    f"| {c['step']}, {c['cpu_s']:.0f} | {psnr[2]} |",
                    flush=True,
                )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(results, indent=1))
        print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
