"""Flow-guided compositing's threshold (``sampling.static_px``) chosen on clips the models trained on, then
reported on the validation clips: a sampling setting picked without looking at the clips it is judged on.

For every flow-guided run of a video ablation (``ABLATION/TASK/conditioner-concat/seed*``), each threshold of
``--px`` is scored on ``--choose-clips`` evenly spaced clips of the train split (``cogrobot eval-video --split train
--set sampling.static_px=X --out ...``, the same models and noise seeds); the threshold with the best PSNR averaged
over the runs is chosen. The chosen one is then scored on ``--clips`` validation clips of every run and set against
the SFT twins' scores on the same clips, from a rescore of the ablation (``scripts/ablation_rescore.py``'s
``--out``, whose SFT runs scored the same clips with the same noise seeds): flow - SFT per seed and over the seeds
(the per-clip difference averaged over them), beside the same for the ablation's own threshold, and by quartile of
the clips' motion (ablation_rescore.py's breakdown). Writes
``OUT/TASK-static-px.md`` and ``.json``; a scoring already in OUT is not done again.

    python scripts/static_px_sweep.py runs/results15/video transfer-cube --rescored runs/results15/video64 \\
        --px 0.5,1,1.5,2.5 --out runs/results15/static-px
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from ablation_rescore import eval_video, motion_quartiles, motion_table  # this folder's

from cogrobot.eval.evaluate import paired, paired_over_seeds
from cogrobot.io import write_json, write_text


def score(run: Path, out: Path, split: str, clips: int, px: float) -> dict:
    """``eval-video`` of ``run`` at threshold ``px`` into ``out`` (kept: a second call reads it)."""
    return eval_video(run, out, "--split", split, "--clips", str(clips), "--set", f"sampling.static_px={px}")


def fmt(d: dict | None) -> str:
    return "n/a" if d is None else f"{d['mean']:+.2f} [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ablation", type=Path, help="the video ablation's --out")
    ap.add_argument("task", help="its dataset (config name), e.g. transfer-cube")
    ap.add_argument("--rescored", type=Path, required=True, help="ablation_rescore.py's --out for the same ablation")
    ap.add_argument("--px", default="0.5,1,1.5,2.5", help="thresholds to try, comma-separated")
    ap.add_argument("--choose-clips", type=int, default=32, help="train-split clips the choice is made on")
    ap.add_argument("--clips", type=int, default=64, help="validation clips (as the rescore scored)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    thresholds = [float(x) for x in args.px.split(",") if x.strip()]
    runs = sorted((args.ablation / args.task / "conditioner-concat").glob("seed*"))
    if not runs or not thresholds:
        sys.exit(f"{args.ablation / args.task}/conditioner-concat: no seed* runs, or no --px given")
    twins = {}
    for run in runs:
        for variant in ("conditioner-none", "conditioner-concat"):
            f = args.rescored / args.task / variant / run.name / "metrics.json"
            if not f.is_file():
                sys.exit(f"{f}: missing; run scripts/ablation_rescore.py {args.ablation} {args.task} first")
            twins[variant, run.name] = json.loads(f.read_text())
    out = args.out / args.task
    choose = {}  # threshold -> mean PSNR over the runs on the train clips
    for px in thresholds:
        per_run = [score(r, out / "train" / f"px{px:g}" / r.name, "train", args.choose_clips, px) for r in runs]
        choose[px] = float(np.mean([m["metrics"]["psnr"]["mean"] for m in per_run]))
    best = max(choose, key=choose.get)
    chosen = {r.name: score(r, out / "val" / f"px{best:g}" / r.name, "val", args.clips, best) for r in runs}
    lines = [
        f"{args.task}: flow-guided compositing's threshold chosen on {args.choose_clips} train-split clips, reported "
        f"on {args.clips} validation clips ({len(runs)} seeds)",
        "",
        "| static_px | " + " | ".join(f"{px:g}" for px in thresholds) + " |",
        "|---|" + "---|" * len(thresholds),
        "| PSNR on train clips, mean over seeds | " + " | ".join(f"{choose[px]:.3f}" for px in thresholds) + " |",
        "",
        f"Chosen: static_px {best:g}. On the validation clips, flow - SFT PSNR (dB), paired per clip:",
        "",
        f"| seed | chosen ({best:g}) | the ablation's own |",
        "|---|---|---|",
    ]
    summary = {"task": args.task, "train_psnr": {f"{k:g}": v for k, v in choose.items()}, "chosen": best, "seeds": {}}
    for r in runs:
        sft, own = twins["conditioner-none", r.name], twins["conditioner-concat", r.name]
        a, b = paired(chosen[r.name], "psnr", "psnr", sft), paired(own, "psnr", "psnr", sft)
        summary["seeds"][r.name] = {"chosen": a, "own": b}
        lines.append(f"| {r.name} | {fmt(a)} | {fmt(b)} |")
    over = [(chosen[r.name], twins["conditioner-none", r.name]) for r in runs]
    own_over = [(twins["conditioner-concat", r.name], twins["conditioner-none", r.name]) for r in runs]
    summary["over_seeds"] = {"chosen": paired_over_seeds(over, "psnr"), "own": paired_over_seeds(own_over, "psnr")}
    both = summary["over_seeds"]
    lines.append(f"| {len(runs)} seeds | {fmt(both['chosen'])} | {fmt(both['own'])} |")
    summary["by_motion"] = motion_quartiles(over)  # the chosen threshold's flow - SFT, by the clips' motion
    lines.append(
        motion_table(summary["by_motion"]).replace("flow - SFT PSNR", f"At static_px {best:g}, flow - SFT PSNR")
    )
    write_json(args.out / f"{args.task}-static-px.json", summary)
    write_text(args.out / f"{args.task}-static-px.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
