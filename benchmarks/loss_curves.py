"""Loss curves of dit-small's training under each speed setting beside float32 eager, two seeds each.

A setting (torch.compile, bf16 autocast) keeps the numerics when its curve differs from fp32
eager's no more than two fp32 eager seeds differ from each other. Each run is the library's Trainer
(AdamW, warm-up, clipping, EMA, a checkpoint halfway) on the same clips, in its own process:

- data: 96 clips of 17 frames at 64x64 from synthetic episodes (a textured square moving at one of
  12 velocities, four colours), each with one of 6 random "instruction" embeddings (32 tokens of
  384, 8 to 32 of them real, the rest padding), encoded once by a frozen random autoencoder of the
  size's preset (seed 0) into the latents the trainer would cache;
- model: dit-small ``small`` (width 256, depth 4, first_frame_pixels on), the sft task (first frame
  and text -> clip), epsilon prediction, built after ``torch.manual_seed(seed)``;
- settings: ``eager`` (fp32, COGROBOT_COMPILE=off), ``compiled`` (fp32, COGROBOT_COMPILE=on), and
  ``bf16`` (COGROBOT_PRECISION=bf16: autocast, emulated and slow on a CPU without native bf16).

    nice .venv/bin/python benchmarks/loss_curves.py                         # eager and compiled, seeds 0 1, 500 steps
    nice .venv/bin/python benchmarks/loss_curves.py --settings eager,compiled,bf16 --png docs/img/dit-loss-curves.png

Printed: the loss (mean of 10 steps, as log.jsonl records it) every 50 steps of every run, then
the mean absolute difference over steps 100-500 between the two eager seeds (the spread) and
between each setting and eager at the same seed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULT = "RESULT "
ENV = {
    "eager": {"COGROBOT_COMPILE": "off", "COGROBOT_PRECISION": "fp32"},
    "compiled": {"COGROBOT_COMPILE": "on", "COGROBOT_PRECISION": "fp32"},
    "bf16": {"COGROBOT_COMPILE": "off", "COGROBOT_PRECISION": "bf16"},
}


def clips(n: int = 96, frames: int = 17, size: int = 64):
    """(n, F, 3, H, W) clips in [-1, 1], (n, 32, 384) text and (n, 32) mask, all from fixed seeds."""
    import numpy as np
    import torch

    from cogrobot.data.synthetic import moving_square_frames

    rng = np.random.default_rng(0)
    colors = [(230, 40, 40), (40, 200, 60), (40, 80, 230), (220, 220, 40)]
    velocities = [(vx, vy) for vx in (-1.5, -0.5, 0.5, 1.5) for vy in (-1.0, 0.0, 1.0)]
    video = []
    for i in range(n):
        f = moving_square_frames(frames, size, velocities[i % 12], seed=i, color=colors[i % 4])
        video.append(torch.from_numpy(f).permute(0, 3, 1, 2).float() / 127.5 - 1)
    g = torch.Generator().manual_seed(0)
    table = torch.randn(6, 32, 384, generator=g)
    lengths = torch.tensor([8, 12, 16, 20, 28, 32])
    ids = torch.from_numpy(rng.integers(0, 6, n))
    mask = torch.arange(32)[None] < lengths[ids][:, None]
    return torch.stack(video), table[ids] * mask[..., None], mask


def train_once(setting: str, seed: int, steps: int, out: Path) -> list[tuple[int, float]]:
    """One training run in this process (its env set by the parent); returns (step, loss) records."""
    import torch

    from cogrobot.config.train import TrainConfig
    from cogrobot.core import VideoBatch
    from cogrobot.registry import get_registry
    from cogrobot.train.data import IndexedLoaderFactory
    from cogrobot.train.loop import Trainer, TrainTask

    reg = get_registry()
    cls = reg.get("generator", "dit-small")
    cfg = {"size": "small", "first_frame_pixels": True}
    torch.manual_seed(0)
    encoder = cls(cfg, text_dim=384).eval()  # the frozen random autoencoder every run shares
    video, text, mask = clips()
    with torch.no_grad():
        latent = torch.cat([encoder.encode(video[i : i + 16]) for i in range(0, len(video), 16)])
        first = torch.cat([encoder.first_frame_condition(video[i : i + 16, 0]) for i in range(0, len(video), 16)])
    items = [{"video": latent[i], "first_frame": first[i], "text": text[i], "mask": mask[i]} for i in range(len(video))]

    def collate(batch):
        stack = lambda k: torch.stack([b[k] for b in batch])  # noqa: E731
        return VideoBatch(
            None,
            None,
            stack("text"),
            stack("mask"),
            latents={"video": stack("video"), "first_frame": stack("first_frame")},
        )

    torch.manual_seed(seed)
    gen = cls(cfg, text_dim=384)
    gen.autoencoder.load_state_dict(encoder.autoencoder.state_dict())
    gen.freeze_autoencoder()
    config = TrainConfig(steps=steps, batch_size=8, log_every=10, checkpoint_every=steps // 2, progress=False)
    loader = IndexedLoaderFactory(items, 8, seed=seed, collate=collate)
    task = TrainTask("sft", gen, gen.loss, loader, 8)
    summary = Trainer(task, config, out, seed=seed, log=lambda m: None).fit()
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines() if line.strip()]
    return [(r["step"], r["loss"]) for r in records], summary


def child(args) -> None:
    import torch

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        curve, summary = train_once(args.setting, args.seed, args.steps, Path(tmp) / "run")
        seconds = time.perf_counter() - t0
    print(RESULT + json.dumps({"curve": curve, "seconds": seconds, "final_loss": summary["final_loss"]}), flush=True)


def run(setting: str, seed: int, args) -> dict:
    env = {**os.environ, **ENV[setting]}
    cmd = [
        sys.executable,
        __file__,
        "--child",
        setting,
        "--seed",
        str(seed),
        "--steps",
        str(args.steps),
        "--threads",
        str(args.threads),
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(RESULT):
            return json.loads(line[len(RESULT) :])
    raise RuntimeError(f"{setting} seed {seed} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--settings", default="eager,compiled", help="comma-separated: eager, compiled, bf16")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--threads", type=int, default=1, help="torch threads of each run (results differ by count)")
    ap.add_argument("--png", default="", help="also plot the curves here")
    ap.add_argument("--out", default="", help="also write the curves as JSON here")
    ap.add_argument("--child", default="", help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        args.setting = args.child
        child(args)
        return
    settings, seeds = args.settings.split(","), [int(s) for s in args.seeds.split(",")]
    if "eager" not in settings:
        settings = ["eager", *settings]
    runs = {}
    for seed in seeds:  # interleaved, so a change in the machine's load hits every setting alike
        for setting in settings:
            r = run(setting, seed, args)
            runs[(setting, seed)] = r
            print(f"{setting:9s} seed {seed}: {r['seconds']:.0f} s, final loss {r['final_loss']:.4f}", flush=True)
    steps = [s for s, _ in runs[("eager", seeds[0])]["curve"]]
    print("\nloss (mean of the 10 steps before) by step")
    print("step  " + "  ".join(f"{s}/{d}" for s in settings for d in seeds))
    for i, step in enumerate(steps):
        if step % 50 == 0:
            print(f"{step:4d}  " + "  ".join(f"{runs[(s, d)]['curve'][i][1]:.4f}" for s in settings for d in seeds))

    first = min(100, args.steps // 5)

    def gap(a, b):
        pairs = [(x[1], y[1]) for x, y in zip(runs[a]["curve"], runs[b]["curve"]) if x[0] >= first]
        return sum(abs(x - y) for x, y in pairs) / len(pairs)

    summary = {}
    if len(seeds) > 1:
        summary["eager seed-to-seed spread"] = gap(("eager", seeds[0]), ("eager", seeds[1]))
    for s in settings[1:]:
        for d in seeds:
            summary[f"{s} vs eager, seed {d}"] = gap((s, d), ("eager", d))
    print(f"\nmean |loss difference| over steps {first}-{args.steps}")
    for k, v in summary.items():
        print(f"  {k:32s} {v:.5f}")
    if args.out:
        Path(args.out).write_text(json.dumps({f"{s}/{d}": r for (s, d), r in runs.items()} | {"summary": summary}))
    if args.png:
        plot(runs, settings, seeds, summary, Path(args.png))


def plot(runs, settings, seeds, summary, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    styles = {"eager": "-", "compiled": "--", "bf16": ":"}
    for (s, d), r in runs.items():
        x = [p[0] for p in r["curve"]]
        y = [p[1] for p in r["curve"]]
        ax.plot(x, y, styles.get(s, "-"), label=f"{s}, seed {d}", color=f"C{seeds.index(d)}")
        base = runs[("eager", d)]["curve"]
        if s != "eager":
            ax2.plot(
                x,
                [a - b[1] for a, b in zip(y, base)],
                styles.get(s, "-"),
                color=f"C{seeds.index(d)}",
                label=f"{s} - eager, seed {d}",
            )
    if len(seeds) > 1:
        a, b = runs[("eager", seeds[0])]["curve"], runs[("eager", seeds[1])]["curve"]
        ax2.plot([p[0] for p in a], [p[1] - q[1] for p, q in zip(a, b)], color="grey", label="eager seed 0 - seed 1")
    ax.set(
        xlabel="step", ylabel="training loss (mean of 10 steps)", yscale="log", title="dit-small small, sft, batch 8"
    )
    ax2.set(xlabel="step", ylabel="loss difference", title="setting - fp32 eager (grey: seed to seed)")
    ax2.axhline(0, color="k", lw=0.5)
    for a in (ax, ax2):
        a.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
