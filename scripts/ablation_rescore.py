"""The video ablation's runs scored again on more validation clips, each beside its own scores.

``cogrobot ablate`` scores every run on ``sampling.clips`` clips (16 in configs/TASK.yaml), too few for a paired
per-clip interval to separate flow from SFT (docs/results.md, sessions 9-11). This scores each run of
``ABLATION/TASK/conditioner-{none,concat}/seed*`` on ``--clips`` evenly spaced validation clips with the same
models and noise seeds (``cogrobot eval-video --out``, so the runs keep their own metrics), into
``OUT/TASK/conditioner-*/seed*/metrics.json``, then writes ``OUT/TASK.md`` and ``.json``: the ablation's table
(mean ± std over the seeds), flow against SFT per seed and over the seeds (the per-clip difference averaged over
them), and where flow's lead comes from: flow - SFT per quartile of the clips' motion (zero flow's EPE), for the
composited clip, flow-to-video's own frames, the clip from the ground-truth flow and a still frame. A run
already scored in OUT is not scored again.

    python scripts/ablation_rescore.py runs/results15/video transfer-cube --clips 64 --out runs/results15/video64
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from cogrobot.eval.evaluate import SFT_TWIN, baseline_sentences
from cogrobot.eval.stats import summarize
from cogrobot.experiment.ablate import COLUMNS, aggregate, markdown, over_seeds
from cogrobot.io import write_json, write_text


def eval_video(run: Path, out: Path, *options: str) -> dict:
    """``cogrobot eval-video --run RUN --out OUT OPTIONS`` (one torch thread) unless OUT holds its scores; them."""
    if not (out / "metrics.json").is_file():
        cmd = [str(Path(sys.executable).parent / "cogrobot"), "--threads", "1", "eval-video", "--run", str(run)]
        subprocess.run([*cmd, *options, "--out", str(out)], check=True)
    return json.loads((out / "metrics.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ablation", type=Path, help="the ablation's --out")
    ap.add_argument("task", help="its dataset (config name), e.g. transfer-cube")
    ap.add_argument("--clips", type=int, default=64)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    variants = ("conditioner-none", "conditioner-concat")
    seeds = sorted({p.name for v in variants for p in (args.ablation / args.task / v).glob("seed*")})
    if not seeds:
        sys.exit(f"{args.ablation / args.task}: no runs under {' or '.join(variants)}/seed*")
    rows, results = [], {}
    for variant in variants:
        for seed in seeds:
            run, out = args.ablation / args.task / variant / seed, args.out / args.task / variant / seed
            result = eval_video(run, out, "--clips", str(args.clips))
            results[variant, seed] = result
            m = result["metrics"]
            values = {k: m[k]["mean"] if m.get(k, {}).get("available") else None for k, _ in COLUMNS}
            rows.append({"dataset": args.task, "variant": variant.replace("-", "="), "seed": seed, **values})
    against, pairs = [], []
    for seed in seeds:
        flow, sft = results["conditioner-concat", seed], results["conditioner-none", seed]
        pairs.append((flow, sft))
        against += [f"{seed}: {line}" for line in baseline_sentences(flow, sft) if SFT_TWIN in line]
    against += over_seeds(pairs) if len(pairs) > 1 else []
    table = aggregate(rows)
    by_motion = motion_quartiles(pairs)
    head = f"{args.task}, {results['conditioner-concat', seeds[0]]['n_clips']} validation clips per run\n\n"
    summary = {"clips": args.clips, "runs": rows, "table": table, "against_sft": against, "by_motion": by_motion}
    write_json(args.out / f"{args.task}.json", summary)
    write_text(args.out / f"{args.task}.md", head + markdown(table, len(seeds), against) + motion_table(by_motion))
    print((args.out / f"{args.task}.md").read_text(), end="")


#: What is set against SFT's PSNR per clip: (metric of the flow run, its name in the table).
AGAINST_SFT = (
    ("psnr", "flow-guided (composited)"),
    ("psnr_generated", "flow-to-video's own frames"),
    ("psnr_gt_flow", "from the ground-truth flow"),
    ("psnr_still", "still frame"),
)


def motion_quartiles(pairs: list[tuple[dict, dict]]) -> list[dict]:
    """Per quartile of the clips by motion (zero flow's EPE on the first seed's clips): the mean over its clips
    of (each AGAINST_SFT metric - SFT's PSNR), every clip's difference averaged over the seeds first; then all
    clips, whose ``all`` holds each difference's summary with its t-interval over the clips."""
    ids = sorted(c["id"] for c in pairs[0][0]["clips"])
    by_id = [({c["id"]: c for c in flow["clips"]}, {c["id"]: c for c in sft["clips"]}) for flow, sft in pairs]
    motion = np.array([by_id[0][0][i]["epe_zero_flow"] for i in ids])
    diffs = {}
    for metric, _ in AGAINST_SFT:
        if any(by_id[0][0][i].get(metric) is None for i in ids):
            continue
        diffs[metric] = np.array([np.mean([f[i][metric] - s[i]["psnr"] for f, s in by_id]) for i in ids])
    out = []
    for part in np.array_split(np.argsort(motion, kind="stable"), 4):
        out.append({"motion_px": float(motion[part].mean()), **{m: float(d[part].mean()) for m, d in diffs.items()}})
    whole = {m: summarize(d.tolist()) for m, d in diffs.items()}  # all clips: with the interval over them
    out.append({"motion_px": float(motion.mean()), **{m: w["mean"] for m, w in whole.items()}, "all": whole})
    return out


def motion_table(rows: list[dict]) -> str:
    """:func:`motion_quartiles` as markdown: one column per quartile, then all clips."""
    head = " | ".join(f"{r['motion_px']:.2f} px" + (" (all)" if r.get("all") else "") for r in rows)
    lines = [
        "",
        "flow - SFT PSNR (dB) per quartile of the clips by motion (zero flow's EPE), averaged over the seeds:",
        "",
    ]
    lines += [f"| against SFT | {head} |", "|---|" + "---|" * len(rows)]
    for metric, name in AGAINST_SFT:
        if metric in rows[0]:
            cells = [f"{r[metric]:+.2f}" for r in rows[:-1]]
            w = rows[-1]["all"][metric]
            cells.append(f"{w['mean']:+.2f} [{w['ci_low']:+.2f}, {w['ci_high']:+.2f}]")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
