"""`cogrobot run` end to end on synthetic episodes, and the ablation over conditioners (tiny sizes)."""

import json
import os
import re

import yaml
from click.testing import CliRunner

from cogrobot.cli import main
from cogrobot.data.episodes import write_episode
from cogrobot.data.synthetic import synthetic_episode
from cogrobot.experiment.ablate import aggregate, markdown, parse_over, variants


def make_config(tmp_path, tiny, **extra):
    """A tiny run config for ``cogrobot run`` over four synthetic episodes."""
    folder = tmp_path / "episodes"
    for i in range(4):
        ep = synthetic_episode(steps=56, velocity=(1.0 + i / 4, 0.5), seed=i, instruction=f"move block {i % 2}")
        write_episode(folder / f"ep{i}.hdf5", ep)
    cfg = {
        "name": "synthetic",
        "output_dir": str(tmp_path / "runs"),
        "flow": tiny.section("flow", "dis"),
        "text_encoder": tiny.section("text_encoder", "minilm"),
        "generator": tiny.section("generator", "dit-small"),
        "data": {**tiny.data_section(), "val_fraction": 0.25, "min_motion": 0.0},
        "train": {**tiny.train_settings, "batch_size": 2, "per_task": {"autoencoder": {"steps": 2}}},
        "sampling": {"clips": 2, "steps": 2, "report_samples": 1},
        "episodes": {"source": "folder", "path": str(folder)},
        **extra,
    }
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_run_end_to_end_then_reuse(tmp_path, tiny):
    config = make_config(tmp_path, tiny, conditioner={"type": "concat"})
    run_dir = tmp_path / "run"
    r = CliRunner().invoke(main, ["run", "--config", str(config), "--run-dir", str(run_dir)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    for stage in ("episodes", "prepare", "autoencoder", "text-to-flow", "video", "evaluate", "report"):
        assert f"[{stage}] done" in r.output, stage
    metrics = json.loads((run_dir / "metrics.json").read_text())["metrics"]
    assert metrics["psnr"]["n"] == 2 and metrics["epe"]["mean"] >= 0
    assert not metrics["lpips"]["available"], "no LPIPS weights were given: it must say unavailable"
    html = (run_dir / "report.html").read_text()
    assert "data:image/gif;base64" in html and "unavailable" in html
    assert (run_dir / "train/flow-to-video/model/model.safetensors").is_file()
    again = CliRunner().invoke(main, ["run", "--config", str(config), "--run-dir", str(run_dir)])
    assert again.exit_code == 0 and "running" not in again.output, again.output
    # damaged or missing outputs are not reused: the stage and the ones after it are recomputed
    weights = run_dir / "train/flow-to-video/model/model.safetensors"
    os.truncate(weights, weights.stat().st_size // 2)
    (run_dir / "metrics.md").unlink()
    fixed = CliRunner().invoke(main, ["run", "--config", str(config), "--run-dir", str(run_dir)])
    assert fixed.exit_code == 0, fixed.output
    assert f"[video] not reused: {weights} changed since it was made" in fixed.output, fixed.output
    for stage in ("video", "evaluate", "report"):
        assert f"[{stage}] done" in fixed.output, stage
    assert "[text-to-flow] reused" in fixed.output and (run_dir / "metrics.md").is_file()
    assert f"report: {run_dir / 'report.html'}" in fixed.output
    # a moved cache is not "reused" through the run's dangling links: the shared stages are remade
    os.rename(tmp_path / "runs/cache", tmp_path / "moved-cache")
    remade = CliRunner().invoke(main, ["run", "--config", str(config), "--run-dir", str(run_dir)])
    assert remade.exit_code == 0, remade.output
    assert "[text-to-flow] done" in remade.output and "[video] done" in remade.output, remade.output
    assert (run_dir / "train/text-to-flow/model/model.safetensors").is_file()


def test_run_output_and_report(tmp_path, tiny):
    """Issue 16 items 14 and 15: 'stage k/N' lines with the elapsed time and an estimate once a training is timed;
    the report's loss curves of every training (through the links into runs/cache) labelled by stage, samples
    from more than one validation episode, and one sentence per baseline in metrics.md and the report."""
    data = {**tiny.data_section(), "val_fraction": 0.5, "min_motion": 0.0}  # two of the four episodes held out
    sampling = {"clips": 4, "steps": 2, "report_samples": 2}
    config = make_config(tmp_path, tiny, conditioner={"type": "concat"}, data=data, sampling=sampling)
    run_dir = tmp_path / "run"
    r = CliRunner().invoke(main, ["run", "--config", str(config), "--run-dir", str(run_dir)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    stages = ("build", "episodes", "prepare", "autoencoder", "text-to-flow", "video", "evaluate", "report")
    for k, stage in enumerate(stages, 1):
        assert f"stage {k}/8: {stage}\n[{stage}] running" in r.output, stage
    done = dict(re.findall(r"\[([a-z-]+)\] (done in .*)", r.output))  # (a progress bar may share the line)
    assert all(" since the run began" in done[stage] for stage in stages), done
    assert all("of training left" not in done[stage] for stage in ("build", "episodes", "prepare")), "nothing timed"
    assert "of training left at the measured" in done["autoencoder"] and "(4 steps)" in done["autoencoder"]
    assert "(2 steps)" in done["text-to-flow"] and "of training left" not in done["video"]  # the last training
    again = CliRunner().invoke(main, ["run", "--config", str(config), "--run-dir", str(run_dir)])
    assert "stage 4/8: autoencoder\n[autoencoder] reused" in again.output, again.output
    # the report: every training's loss curve, by stage
    html = (run_dir / "report.html").read_text()
    assert 'alt="loss curves: autoencoder, text-to-flow, flow-to-video"' in html, html[:3000]
    assert "autoencoder (2 steps" in html and "text-to-flow (2 steps" in html and "flow-to-video (2 steps" in html
    # samples from both validation episodes
    evaluate = json.loads((run_dir / "stages/evaluate/done.json").read_text())["result"]
    assert len(evaluate["ids"]) == 2 and len({i.split("@")[0] for i in evaluate["ids"]}) == 2, evaluate["ids"]
    # one sentence per baseline, from the numbers in metrics.json
    table = (run_dir / "metrics.md").read_text()
    metrics = json.loads((run_dir / "metrics.json").read_text())["metrics"]
    lo, hi = metrics["psnr_minus_still"]["ci_low"], metrics["psnr_minus_still"]["ci_high"]
    verb = "beats" if lo > 0 else "does not beat" if hi < 0 else "ties with"  # the wording: tests/test_metrics.py
    assert f"- Flow-guided video {verb} copying the first frame" in table, table
    for baseline in ("predicting no motion", "the autoencoder's reconstruction", "given the ground-truth flow"):
        assert baseline in table and baseline in html.replace("&#x27;", "'"), baseline
    assert table in r.output  # cogrobot run prints metrics.md, the sentences included


def test_a_runs_report_shows_the_held_out_curves_of_its_scored_trainings(tmp_path, tiny):
    config = make_config(tmp_path, tiny, conditioner={"type": "concat"})
    run_dir = tmp_path / "run"
    sets = ["--set", "train.eval_every=1", "--set", "train.eval_clips=1"]
    r = CliRunner().invoke(main, ["run", "--config", str(config), "--run-dir", str(run_dir), *sets])
    assert r.exit_code == 0, r.output
    html = (run_dir / "report.html").read_text()
    assert (
        "<h2>Held-out scores</h2>" in html and 'alt="held-out scores: autoencoder, text-to-flow, flow-to-video"' in html
    )
    for task, metric in (("autoencoder", "psnr"), ("text-to-flow", "epe"), ("flow-to-video", "psnr")):
        best = json.loads((run_dir / f"train/{task}/summary.json").read_text())["validation"]
        assert f"{task}: 2 evaluations, best {metric} {best['best']:.4g} at step {best['best_step']}" in html, task
    plain = CliRunner().invoke(main, ["run", "--config", str(config), "--run-dir", str(tmp_path / "plain")])
    assert plain.exit_code == 0 and "Held-out scores" not in (tmp_path / "plain/report.html").read_text()


def test_a_shared_training_shows_in_the_run_while_it_trains(tmp_path, tiny):
    """The autoencoder and text-to-flow train in the output_dir's shared cache; the run's train/<task> links to
    them from the start, so `cogrobot train curves RUN` shows a training still running."""
    from cogrobot.config import load_config
    from cogrobot.experiment.stages import run_experiment
    from cogrobot.registry import get_registry
    from cogrobot.train.curves import find_curves

    cfg = load_config(make_config(tmp_path, tiny, conditioner={"type": "concat"}), sets=["train.eval_every=1"])
    run_dir, seen = tmp_path / "run", {}

    def log(line: str):
        for task in ("autoencoder", "text-to-flow"):
            if line.startswith(f"[{task}] step 1: held-out"):  # mid-training: the first of two held-out scores
                seen[task] = [(c["task"], c["status"], len(c["rows"])) for c in find_curves([run_dir])]

    run_experiment(cfg, run_dir, registry=get_registry(), log=log)
    assert seen["autoencoder"] == [("autoencoder", "unfinished", 1)], seen
    assert ("text-to-flow", "unfinished", 1) in seen["text-to-flow"], seen
    assert (run_dir / "train/text-to-flow").is_symlink() and "cache" in str((run_dir / "train/text-to-flow").resolve())


def test_ablation_table_over_conditioners(tmp_path, tiny):
    config = make_config(tmp_path, tiny)
    out = tmp_path / "abl"
    r = CliRunner().invoke(
        main, ["ablate", str(config), "--over", "conditioner=none,concat", "--out", str(out)], catch_exceptions=False
    )
    assert r.exit_code == 0, r.output
    assert r.output.count("[episodes] reused") == 1 and r.output.count("[autoencoder] reused") == 1
    table = json.loads((out / "ablation.json").read_text())["table"]
    assert [e["variant"] for e in table] == ["conditioner=none", "conditioner=concat"]
    assert table[0]["epe"] is None and table[1]["epe"]["n"] == 1, "SFT has no generated flow to score"
    assert "| synthetic | conditioner=concat |" in (out / "ablation.md").read_text()
    against, ssim = json.loads((out / "ablation.json").read_text())["against_sft"]  # issue 16 item 14: SFT when present
    assert against.startswith("synthetic | conditioner=concat | seed 0: Flow-guided video ") and "SFT video" in against
    assert " dB" in against and " SSIM" in ssim and "SFT video" in ssim, (against, ssim)  # PSNR, then SSIM
    assert f"- {against}" in (out / "ablation.md").read_text() and f"- {ssim}" in (out / "ablation.md").read_text()
    assert (out / "synthetic/ablation.md").read_text() == (out / "ablation.md").read_text()  # its dataset's table
    # a later call on the same --out for another dataset rewrites out/'s table but keeps out/synthetic/'s
    r = CliRunner().invoke(
        main, ["ablate", str(config), "--set", "name=other", "--over", "conditioner=concat", "--out", str(out)],
        catch_exceptions=False,
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "| other | conditioner=concat |" in (out / "ablation.md").read_text()
    assert "| other |" in (out / "other/ablation.md").read_text()
    kept = json.loads((out / "synthetic/ablation.json").read_text())
    assert [e["variant"] for e in kept["table"]] == ["conditioner=none", "conditioner=concat"] and kept["against_sft"]


def test_an_ablation_shared_by_shards_then_tabled_reuses_every_run(tmp_path, tiny):
    """`--shard I/N` runs every N-th run; the shards together make them all, and the call without --shard only
    reuses them and writes the table. A bad shard is a one-line error naming the option."""
    config = make_config(tmp_path, tiny)
    out = tmp_path / "abl"
    common = ["ablate", str(config), "--over", "conditioner=none,concat", "--out", str(out)]
    made = []
    for shard in ("0/2", "1/2"):
        r = CliRunner().invoke(main, [*common, "--shard", shard], catch_exceptions=False)
        assert r.exit_code == 0, r.output
        assert f"shard {shard}: 1 of the runs done" in r.output and not (out / "ablation.md").exists(), r.output
        made += [line.split(" -> ")[1] for line in r.output.splitlines() if line.startswith("== ")]
    assert made == [str(out / "synthetic/conditioner-none/seed0"), str(out / "synthetic/conditioner-concat/seed0")]
    r = CliRunner().invoke(main, common, catch_exceptions=False)
    assert r.exit_code == 0 and "running" not in r.output and r.output.count("] reused") >= 8, r.output
    assert [e["variant"] for e in json.loads((out / "ablation.json").read_text())["table"]] == [
        "conditioner=none",
        "conditioner=concat",
    ]
    r = CliRunner().invoke(main, [*common, "--shard", "2/2"])
    assert r.exit_code == 2 and "--shard '2/2': expected I/N with 0 <= I < N" in r.output, r.output


def test_ablation_checks_every_variant_before_training(tmp_path, tiny):
    """A bad value in the last variant fails at once, naming it and the valid choices; nothing is trained."""
    config = make_config(tmp_path, tiny)
    out = tmp_path / "abl"
    r = CliRunner().invoke(main, ["ablate", str(config), "--over", "conditioner=none,bogus", "--out", str(out)])
    assert r.exit_code == 2, r.output
    assert "conditioner=bogus" in r.output and "unknown conditioner 'bogus'" in r.output, r.output
    assert "concat" in r.output and "Traceback" not in r.output, "the valid choices, on one line"
    assert "==" not in r.output and not out.exists() and not (tmp_path / "runs").exists(), "nothing ran"


def test_grid_and_aggregation_by_hand():
    assert variants(parse_over(["conditioner=none,concat", "seed=1,2"])) == [
        {"conditioner": "none", "seed": "1"},
        {"conditioner": "none", "seed": "2"},
        {"conditioner": "concat", "seed": "1"},
        {"conditioner": "concat", "seed": "2"},
    ]
    rows = [
        {
            "dataset": "d",
            "variant": "v",
            "seed": s,
            "psnr": p,
            "ssim": 0.5,
            "lpips": None,
            "fvd": None,
            "epe": None,
            "epe_zero_flow": 1.0,
        }
        for s, p in ((0, 20.0), (1, 22.0))
    ]
    (entry,) = aggregate(rows)
    assert entry["psnr"] == {"mean": 21.0, "std": 2**0.5, "n": 2} and entry["lpips"] is None
    assert "21.000 ± 1.414" in markdown([entry], 2)


def test_an_exact_flow_run_records_geometry_with_its_demonstrations():
    from cogrobot.assembler import Assembler
    from cogrobot.config import load_config
    from cogrobot.experiment.stages import _episodes_fingerprint, _needs_geometry
    from cogrobot.registry import get_registry

    exact = Assembler(load_config(None, {"flow": "exact"}), get_registry())
    dis = Assembler(load_config(None, {"flow": "dis"}), get_registry())
    assert _needs_geometry(exact) and not _needs_geometry(dis)
    assert _episodes_fingerprint(exact) != _episodes_fingerprint(dis)  # the demos are made again, with geometry


def test_progress_estimates_at_the_latest_trainings_rate():
    """A cheap autoencoder step must not dilute the generators' estimate: after text-to-flow (1 s/step),
    the video's 100 steps are estimated at 1 s/step, not at the pooled (0.01 * 100 + 1 * 100) / 200."""
    from cogrobot.experiment.pipeline import Progress, Stage

    def stage(name, steps):
        return Stage(name, run=lambda ctx, out: {}, reads=(), steps=(lambda a: steps) if steps else None)

    stages = [stage("autoencoder", 100), stage("text-to-flow", 100), stage("video", 100), stage("evaluate", 0)]
    progress = Progress(stages, assembler=None, log=lambda line: None)
    assert "(200 steps)" in progress.done("autoencoder", 1.0, {}) and "0.01 s/step" in progress.done(
        "autoencoder", 1.0, {}
    )
    after = progress.done("text-to-flow", 100.0, {"steps_this_run": 100})
    assert "about 2 min of training left at the measured 1 s/step (100 steps)" in after, after
    resumed = progress.done("text-to-flow", 50.0, {"steps_this_run": 25})  # a resume ran fewer steps
    assert "at the measured 2 s/step" in resumed, resumed
    assert "of training left" not in progress.done("video", 100.0, {})
