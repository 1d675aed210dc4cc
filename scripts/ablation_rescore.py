"""The video ablation's runs scored again on more validation clips, each beside its own scores.

``cogrobot ablate`` scores every run on ``sampling.clips`` clips (16 in configs/TASK.yaml), too few for a paired
per-clip interval to separate flow from SFT (docs/results.md, sessions 9-11). This scores each run of
``ABLATION/TASK/conditioner-{none,concat}/seed*`` on ``--clips`` evenly spaced validation clips with the same
models and noise seeds (``cogrobot eval-video --out``, so the runs keep their own metrics), into
``OUT/TASK/conditioner-*/seed*/metrics.json``, then writes ``OUT/TASK.md`` and ``.json``: the ablation's table
(mean ± std over the seeds), flow against SFT per seed and over the seeds (the per-clip difference averaged over
them). A run already scored in OUT is not scored again.

    python scripts/ablation_rescore.py runs/results15/video transfer-cube --clips 64 --out runs/results15/video64
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from cogrobot.eval.evaluate import SFT_TWIN, baseline_sentences
from cogrobot.experiment.ablate import COLUMNS, aggregate, markdown, over_seeds
from cogrobot.io import write_json, write_text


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
            if not (out / "metrics.json").is_file():
                cmd = [
                    str(Path(sys.executable).parent / "cogrobot"),
                    "--threads",
                    "1",
                    "eval-video",
                    "--run",
                    str(run),
                    "--clips",
                    str(args.clips),
                ]
                subprocess.run([*cmd, "--out", str(out)], check=True)
            result = json.loads((out / "metrics.json").read_text())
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
    head = f"{args.task}, {results['conditioner-concat', seeds[0]]['n_clips']} validation clips per run\n\n"
    summary = {"clips": args.clips, "runs": rows, "table": table, "against_sft": against}
    write_json(args.out / f"{args.task}.json", summary)
    write_text(args.out / f"{args.task}.md", head + markdown(table, len(seeds), against))
    print((args.out / f"{args.task}.md").read_text(), end="")


if __name__ == "__main__":
    main()
