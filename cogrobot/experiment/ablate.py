"""``cogrobot ablate``: the same experiment over variants and seeds, summarised like the paper's Table 3.

Every variant of every dataset (config file) runs with the same data, seeds and training budget:
they differ only in the overridden fields. All runs share one ``output_dir``, so the stages that do
not read the overridden fields (episodes, prepared clips, the autoencoder, text-to-flow) are made
once and reused from the cache.

Before anything runs, every run's config is resolved against the registry and its plugins looked
up (:func:`dry_check`), so a bad value in the last variant fails at once, not after the first
variants have trained.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np

from cogrobot.config import SLOTS, load_config
from cogrobot.core.errors import CogrobotError, ConfigError
from cogrobot.io import write_json, write_text

COLUMNS = (
    ("psnr", "PSNR ↑"),
    ("ssim", "SSIM ↑"),
    ("lpips", "LPIPS ↓"),
    ("fvd", "FVD ↓"),
    ("epe", "Flow EPE (px) ↓"),
    ("epe_zero_flow", "EPE of zero flow (px)"),
    ("psnr_still", "PSNR of a still frame"),
    ("psnr_autoencoder", "PSNR of the autoencoder (ceiling)"),
    ("psnr_gt_flow", "PSNR from GT flow"),
)


def parse_over(items: list[str]) -> list[tuple[str, list[str]]]:
    """``["conditioner=none,concat"]`` -> ``[("conditioner", ["none", "concat"])]``."""
    out = []
    for item in items:
        key, sep, values = item.partition("=")
        vals = [v.strip() for v in values.split(",") if v.strip()]
        if not sep or not key.strip() or not vals:
            raise ConfigError(f"--over '{item}': expected KEY=VALUE1,VALUE2,...")
        out.append((key.strip(), vals))
    return out


def variants(over: list[tuple[str, list[str]]]) -> list[dict[str, str]]:
    """Cartesian product of the ``--over`` values, as {key: value} dicts."""
    if not over:
        return [{}]
    keys = [k for k, _ in over]
    return [dict(zip(keys, combo)) for combo in itertools.product(*(v for _, v in over))]


def label(variant: dict[str, str]) -> str:
    return ",".join(f"{k}={v}" for k, v in variant.items()) or "base"


def _config_for(path, variant: dict[str, str], sets: list[str], seed: int, out: Path):
    types = {k: v for k, v in variant.items() if k in SLOTS}
    assigns = [f"{k}={v}" for k, v in variant.items() if k not in SLOTS]
    base = load_config(path, sets=list(sets))
    return load_config(path, types, [*sets, *assigns, f"seed={base.seed + seed}", f"output_dir={out}"])


def dry_check(cfg, registry, what: str):
    """Resolve ``cfg`` (every slot's plugin looked up, its params validated) and build its conditioner
    sized for its generator (small); a bad value is the plugin's one-line error prefixed with ``what``."""
    from cogrobot.assembler import Assembler

    try:
        asm = Assembler(cfg, registry)
        _ = (asm.uses_flow, asm.trains_autoencoder)  # the questions a run asks first, answered from the classes
        gen, cond = asm.config.generator, asm.config.conditioner
        if gen is not None:  # data.history_frames: a generator that takes it, a run whose text-to-flow uses it
            for task in ("text-to-flow", asm.video_task):
                asm.history_frames(task)
        if gen is not None and cond is not None:
            cls = asm.cls("generator")
            latent_channels, context_dim = cls.conditioner_dims(cls.parse_config(gen.params))
            registry.build(
                "conditioner", cond.type, cond.params, latent_channels=latent_channels, context_dim=context_dim
            )
    except CogrobotError as exc:
        raise type(exc)(f"{what}: {exc}") from None


def parse_shard(text: str) -> tuple[int, int]:
    """``"1/2"`` -> ``(1, 2)``: shard 1 of 2 runs jobs 1, 3, 5, ... of the ablation (numbered from 0)."""
    index, sep, count = text.partition("/")
    try:
        i, n = int(index), int(count)
    except ValueError:
        i, n = -1, 0
    if not sep or n < 1 or not 0 <= i < n:
        raise ConfigError(f"--shard '{text}': expected I/N with 0 <= I < N, e.g. 0/2 and 1/2 for two processes")
    return i, n


def _metric(summary: dict, key: str) -> float | None:
    value = summary.get(key)
    return float(value) if isinstance(value, (int, float)) else None


def run_ablation(
    configs: list[str | None],
    over: list[str],
    seeds: int,
    out: str | Path,
    registry,
    sets: list[str] = (),
    log=print,
    plan: bool = False,
    shard: tuple[int, int] | None = None,
) -> dict:
    """Run every (dataset, variant, seed); write ``ablation.json`` and ``ablation.md`` into ``out`` (every dataset of
    this call) and into ``out/DATASET`` (that dataset's runs only, kept when a later call with the same ``out``
    ablates another dataset and rewrites ``out``'s). ``plan``: only
    say, run by run, which stages would be reused and which would run; returns ``{"plan": [...]}``, writes nothing.

    ``shard=(i, n)``: run only every n-th job from job i (in the order variant by variant, seed by seed), so n
    processes share the work; a stage two of them need is made by one while the other waits (the pipeline's lock),
    then reused. A shard writes no table: the same call without ``shard`` reuses every run and writes it."""
    from cogrobot.experiment.stages import run_experiment

    out = Path(out)
    grid = variants(parse_over(over))
    jobs = []  # every run's config resolved and its plugins looked up before the first one trains
    for path in configs:
        dataset = load_config(path, sets=list(sets)).name
        for variant in grid:
            for s in range(seeds):
                what = f"--over {label(variant)}" + (f" ({path})" if path else "")
                cfg = _config_for(path, variant, sets, s, out)
                dry_check(cfg, registry, what)
                run_dir = out / dataset / label(variant).replace("=", "-").replace(",", "_") / f"seed{s}"
                jobs.append((dataset, variant, s, cfg, run_dir))
    if shard is not None:
        jobs = jobs[shard[0] :: shard[1]]
    if plan:
        plans, planned = [], set()  # the shared stages an earlier run would make: the later ones reuse them
        for dataset, variant, s, cfg, run_dir in jobs:
            log(f"== {dataset} | {label(variant)} | seed {s} -> {run_dir}")
            ctx = run_experiment(cfg, run_dir, registry=registry, plan=True, planned=planned, log=log)
            plans.append({"run_dir": str(run_dir), "stages": ctx.plan})
        return {"plan": plans}
    rows = []
    for dataset, variant, s, cfg, run_dir in jobs:
        log(f"== {dataset} | {label(variant)} | seed {s} -> {run_dir}")
        ctx = run_experiment(cfg, run_dir, registry=registry, log=log)
        summary = ctx.results.get("evaluate", {})
        rows.append(
            {
                "dataset": dataset,
                "variant": label(variant),
                "seed": s,
                "run_dir": str(run_dir),
                **{k: _metric(summary, k) for k, _ in COLUMNS},
            }
        )
    if shard is not None:
        return {"over": over, "seeds": seeds, "runs": rows, "shard": list(shard)}
    datasets = list(dict.fromkeys(r["dataset"] for r in rows))
    for dataset in datasets:  # out/DATASET/: that dataset's table, which a later call on another dataset keeps
        _write_table(out / dataset, [r for r in rows if r["dataset"] == dataset], [j for j in jobs if j[0] == dataset],
                     over, seeds)  # fmt: skip
    return _write_table(out, rows, jobs, over, seeds)  # out/: this call's table, every dataset in it


def _write_table(where: Path, rows: list[dict], jobs: list[tuple], over: list[str], seeds: int) -> dict:
    table = aggregate(rows)
    against = against_sft(jobs)
    result = {"over": over, "seeds": seeds, "runs": rows, "table": table, "against_sft": against}
    write_json(where / "ablation.json", result)
    write_text(where / "ablation.md", markdown(table, seeds, against))
    return result


def against_sft(jobs: list[tuple]) -> list[str]:
    """Sentences per flow-guided run that has an SFT twin (the same dataset, seed and other values with
    ``conditioner=none``): does it beat it on PSNR, SSIM (and LPIPS where scored), paired over the clips
    both scored (see ``baseline_sentences``); then, for a variant with two seeds or more, the same over its
    seeds (:func:`over_seeds`)."""
    from cogrobot.eval.evaluate import SFT_TWIN, baseline_sentences
    from cogrobot.rundir import RunDir

    runs = {(d, label(v), s): run_dir for d, v, s, _, run_dir in jobs}
    out = []
    pairs: dict[tuple[str, str], list] = {}  # (dataset, variant) -> (result, twin's result) per seed
    for dataset, variant, s, _, run_dir in jobs:
        if variant.get("conditioner", "none") == "none":
            continue
        twin = runs.get((dataset, label({**variant, "conditioner": "none"}), s))
        files = [RunDir(r).metrics_file for r in (run_dir, twin) if r is not None]
        if len(files) < 2 or not all(f.is_file() for f in files):
            continue
        result, sft = (json.loads(f.read_text()) for f in files)
        pairs.setdefault((dataset, label(variant)), []).append((result, sft))
        for sentence in baseline_sentences(result, sft):
            if SFT_TWIN in sentence:  # one per metric both scored (PSNR, SSIM, LPIPS)
                out.append(f"{dataset} | {label(variant)} | seed {s}: {sentence}")
    for (dataset, name), group in pairs.items():
        if len(group) > 1:
            out += [f"{dataset} | {name} | {line}" for line in over_seeds(group)]
    return out


def over_seeds(pairs: list[tuple[dict, dict]]) -> list[str]:
    """Whether flow-guided runs beat their SFT twins over several training seeds: one sentence per metric of
    ``SFT_METRICS`` all scored, from the per-clip difference averaged over the seeds
    (:func:`~cogrobot.eval.evaluate.paired_over_seeds`). ``pairs``: (flow run's result, its twin's) per seed."""
    from cogrobot.eval.evaluate import SFT_METRICS, SFT_TWIN, paired_over_seeds, verdict

    out = []
    for metric in SFT_METRICS:
        if not all(r["metrics"].get(metric, {}).get("available") for pair in pairs for r in pair):
            continue
        diff = paired_over_seeds(pairs, metric)
        if diff is not None:
            info = pairs[0][0]["metrics"][metric]
            line = verdict("Flow-guided video", SFT_TWIN, diff, info["unit"], info["better"], info.get("label", metric))
            out.append(f"{len(pairs)} seeds, per clip averaged over them: {line}")
    return out


def aggregate(rows: list[dict]) -> list[dict]:
    """Mean and sample std across seeds per (dataset, variant) and metric; None where unavailable."""
    table = []
    keys = list(dict.fromkeys((r["dataset"], r["variant"]) for r in rows))
    for dataset, variant in keys:
        group = [r for r in rows if (r["dataset"], r["variant"]) == (dataset, variant)]
        entry = {"dataset": dataset, "variant": variant, "seeds": len(group)}
        for key, _ in COLUMNS:
            vals = [r[key] for r in group if r.get(key) is not None]  # rows from older runs may lack a metric
            entry[key] = (
                {
                    "mean": float(np.mean(vals)),
                    "std": float(np.std(vals, ddof=1)) if len(vals) > 1 else None,
                    "n": len(vals),
                }
                if vals
                else None
            )
        table.append(entry)
    return table


def markdown(table: list[dict], seeds: int, against: list[str] = ()) -> str:
    """The table in the paper's Table 3 shape: one row per dataset and method; then, per flow-guided run
    with an SFT twin, whether it beats it (``against``, from :func:`against_sft`)."""
    head = "| Dataset | Method | " + " | ".join(name for _, name in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    for e in table:
        cells = []
        for key, _ in COLUMNS:
            v = e[key]
            if v is None:
                cells.append("unavailable" if key in ("lpips", "fvd") else "n/a")
            else:
                cells.append(f"{v['mean']:.3f}" + (f" ± {v['std']:.3f}" if v["std"] is not None else ""))
        lines.append(f"| {e['dataset']} | {e['variant']} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(f"Mean ± sample std over {seeds} seed(s); each run scores its validation clips (see its metrics.md).")
    if against:
        lines += ["", *(f"- {line}" for line in against)]
    return "\n".join(lines) + "\n"


def load_ablation(out: str | Path) -> dict:
    return json.loads((Path(out) / "ablation.json").read_text())
