"""Run stages: reuse by key, shared cache across runs, redo downstream on change, resume after a crash."""

import json
import os
from pathlib import Path

import pytest

from cogrobot.config import load_config
from cogrobot.experiment.pipeline import Stage, run_pipeline
from cogrobot.registry import get_registry


def make_stages(calls, fail_at=None):
    def body(name):
        def run(ctx, out):
            calls.append(name)
            if name == fail_at:
                raise RuntimeError(f"{name} died")
            (out / "artifact.txt").write_text(name)
            return {"name": name, "upstream": sorted(ctx.results)}

        return run

    return [
        Stage("data", body("data"), reads=("seed",), shared=True),
        Stage("train", body("train"), reads=("conditioner",)),
        Stage("score", body("score"), reads=()),
    ]


def cfg(tmp_path, *sets):
    return load_config(None, sets=[f"output_dir={tmp_path}", *sets])


def wait_until_logged(log: list[str], text: str, thread, seconds: float = 10.0) -> None:
    """Wait (at most ``seconds``) until a message of ``log`` contains ``text`` or ``thread`` has ended."""
    for _ in range(int(seconds / 0.05)):
        if any(text in m for m in log):
            return
        thread.join(0.05)


def test_reuse_shared_cache_and_downstream_redo(tmp_path):
    calls = []
    ctx = run_pipeline(
        cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=make_stages(calls), log=lambda m: None
    )
    assert calls == ["data", "train", "score"]
    assert ctx.results["score"]["upstream"] == ["data", "train"]
    assert (ctx.outputs["data"] / "artifact.txt").read_text() == "data"
    assert ctx.outputs["data"].parent == tmp_path / "cache"
    calls.clear()
    run_pipeline(cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=make_stages(calls), log=lambda m: None)
    assert calls == [], "a second run of the same config must only reuse"
    # another run (another conditioner) reuses the shared data stage from the cache, redoes the rest
    run_pipeline(
        cfg(tmp_path, "conditioner.type=none"),
        tmp_path / "b",
        registry=get_registry(),
        stages=make_stages(calls),
        log=lambda m: None,
    )
    assert calls == ["train", "score"]
    record = json.loads((tmp_path / "b/stages/data/done.json").read_text())
    assert record["path"] == str(ctx.outputs["data"])
    # a change upstream redoes everything downstream
    calls.clear()
    run_pipeline(
        cfg(tmp_path, "seed=4"), tmp_path / "c", registry=get_registry(), stages=make_stages(calls), log=lambda m: None
    )
    assert calls == ["data", "train", "score"]


def test_two_runs_at_once_make_a_shared_stage_once(tmp_path):
    """Two runs needing the same shared stage at the same time (ablation shards: here threads, each holding its own
    lock handle, as two processes would): the second waits while the first makes it, then reuses it."""
    import threading

    calls, second_log, errors = [], [], []
    making, release = threading.Event(), threading.Event()

    def data(ctx, out):
        calls.append("data")
        making.set()
        assert release.wait(20)
        (out / "artifact.txt").write_text("data")
        return {}

    def run(run_dir, log, *sets):
        stages = [Stage("data", data, reads=("seed",), shared=True), Stage("train", lambda c, o: {}, reads=())]
        try:
            run_pipeline(cfg(tmp_path, *sets), run_dir, registry=get_registry(), stages=stages, log=log)
        except Exception as exc:  # noqa: BLE001 - reported by the assertion below
            errors.append(exc)

    first = threading.Thread(target=run, args=(tmp_path / "a", lambda m: None))
    first.start()
    assert making.wait(20)
    second = threading.Thread(target=run, args=(tmp_path / "b", second_log.append, "conditioner.type=none"))
    second.start()
    # the second run says it waits, and does not make the stage itself
    wait_until_logged(second_log, "[data] waiting for another run making it or checking it", second)
    assert any("waiting for another run" in m for m in second_log) and calls == ["data"], second_log
    release.set()
    first.join(20)
    second.join(20)
    assert not errors, errors
    assert calls == ["data"] and any(m.startswith("[data] reused") for m in second_log), second_log


def test_a_second_process_running_the_same_run_waits_for_the_first_then_reuses_its_stages(tmp_path):
    """An unsharded `ablate` started while a shard still runs one of its runs (here a second thread on the same run
    folder, with its own lock handle as another process has): it waits for the whole run, not only for the shared
    stage, so it never makes the run's own stages over the files the first is writing; then it reuses them."""
    import threading

    calls, second_log, errors = [], [], []
    training, release = threading.Event(), threading.Event()

    def train(ctx, out):  # the run's own (unshared) stage
        calls.append("train")
        training.set()
        assert release.wait(20)
        (out / "artifact.txt").write_text("train")
        return {}

    def run(log):
        stages = [Stage("data", lambda c, o: {}, reads=("seed",), shared=True), Stage("train", train, reads=())]
        try:
            run_pipeline(cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=stages, log=log)
        except Exception as exc:  # noqa: BLE001 - reported by the assertion below
            errors.append(exc)

    first = threading.Thread(target=run, args=(lambda m: None,))
    first.start()
    assert training.wait(20)
    second = threading.Thread(target=run, args=(second_log.append,))
    second.start()
    wait_until_logged(second_log, "waiting for another process running", second)
    assert [m for m in second_log if "waiting" in m] == [f"waiting for another process running {tmp_path / 'a'}"]
    assert calls == ["train"], calls  # the second has not started the stage the first is making
    release.set()
    first.join(20)
    second.join(20)
    assert not errors, errors
    assert calls == ["train"] and any(m.startswith("[train] reused") for m in second_log), second_log


def test_a_run_folder_of_another_config_is_refused_before_anything_is_written(tmp_path):
    run_pipeline(cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=make_stages([]), log=lambda m: None)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    with pytest.raises(Exception, match="holds a run of a different config"):
        run_pipeline(
            cfg(tmp_path, "seed=9"), tmp_path / "a", registry=get_registry(), stages=make_stages([]), log=lambda m: None
        )
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_a_shared_stage_made_by_another_run_from_this_runs_upstream_is_reused(tmp_path):
    """Run a makes the shared `data`; before it reaches the shared `prep` after it, run b (another process: here a
    thread) reuses that data and makes prep. Run a then reuses b's prep (made from the data a just made) instead of
    making it a second time over the files b's later stages read; a prep older than a's data is still redone."""
    import threading
    import time

    calls, b_done = [], threading.Event()

    def body(name, pause=0.0):
        def run(ctx, out):
            calls.append(name)
            time.sleep(pause)  # its record is written after the data's, on a coarse file clock too
            (out / "artifact.txt").write_text(name)
            return {}

        return run

    def stages():
        return [
            Stage("data", body("data"), reads=("seed",), shared=True),
            Stage("prep", body("prep", 0.05), reads=("seed",), shared=True, after=("data",)),
        ]

    def a_log(message):  # run a stops between its two stages until run b has finished
        if message.startswith("stage 2/2: prep"):
            assert b_done.wait(20)

    def b():
        run_pipeline(cfg(tmp_path), tmp_path / "b", registry=get_registry(), stages=stages(), log=lambda m: None)
        b_done.set()

    def a_log_starting_b(message):
        if message.startswith("[data] done"):
            threading.Thread(target=b).start()
        a_log(message)

    ctx = run_pipeline(cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=stages(), log=a_log_starting_b)
    assert calls == ["data", "prep"], calls
    assert ctx.plan["prep"] == "reused"
    # the data made again (its output changed): the prep made from the old data is redone
    (ctx.outputs["data"] / "artifact.txt").write_text("changed")
    time.sleep(0.05)
    run_pipeline(cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=stages(), log=lambda m: None)
    assert calls == ["data", "prep", "data", "prep"], calls


def test_killed_stage_resumes_from_last_completed(tmp_path):
    calls = []
    with pytest.raises(RuntimeError, match="train died"):
        run_pipeline(
            cfg(tmp_path),
            tmp_path / "r",
            registry=get_registry(),
            stages=make_stages(calls, fail_at="train"),
            log=lambda m: None,
        )
    assert not (tmp_path / "r/stages/train/done.json").exists()
    calls.clear()
    run_pipeline(cfg(tmp_path), tmp_path / "r", registry=get_registry(), stages=make_stages(calls), log=lambda m: None)
    assert calls == ["train", "score"]


def _run(tmp_path, run_dir, calls, logs=None):
    log = logs.append if logs is not None else (lambda m: None)
    return run_pipeline(cfg(tmp_path), run_dir, registry=get_registry(), stages=make_stages(calls), log=log)


@pytest.mark.parametrize(
    "damage, why",
    [
        (lambda f: f.unlink(), "is missing"),
        (lambda f: f.write_text("tr"), "changed since it was made (2 bytes, not 5)"),
        (lambda f: f.write_text("TRAIN"), "changed since it was made (its digest differs)"),  # same size
    ],
)
def test_a_stage_is_reused_only_while_its_outputs_are_intact(tmp_path, damage, why):
    calls, logs = [], []
    ctx = _run(tmp_path, tmp_path / "a", calls)
    record = json.loads((tmp_path / "a/stages/train/done.json").read_text())
    assert set(record["outputs"]) == {"stages/train/artifact.txt"}, "named inside the run: a copy checks its own"
    artifact = ctx.outputs["train"] / "artifact.txt"
    damage(artifact)
    calls.clear()
    _run(tmp_path, tmp_path / "a", calls, logs)
    assert calls == ["train", "score"], "the damaged stage and everything after it are recomputed"
    assert f"[train] not reused: {artifact} {why}" in logs, logs
    assert artifact.read_text() == "train"
    calls.clear()
    _run(tmp_path, tmp_path / "a", calls)
    assert calls == [], "recomputed outputs are recorded again"


def test_a_moved_cache_is_recomputed_and_a_copied_run_checks_its_own_files(tmp_path):
    import shutil

    calls = []
    ctx = _run(tmp_path, tmp_path / "a", calls)
    shutil.copytree(tmp_path / "a", tmp_path / "copy")
    (tmp_path / "copy/stages/score/artifact.txt").unlink()
    calls.clear()
    _run(tmp_path, tmp_path / "copy", calls)
    assert calls == ["score"]
    shutil.move(ctx.outputs["data"], tmp_path / "moved")
    calls.clear()
    _run(tmp_path, tmp_path / "a", calls)
    assert calls == ["data", "train", "score"]


def test_records_from_before_outputs_were_listed_are_still_reused(tmp_path):
    calls = []
    _run(tmp_path, tmp_path / "a", calls)
    for name in ("train", "score"):
        done = tmp_path / "a/stages" / name / "done.json"
        record = json.loads(done.read_text())
        del record["outputs"]
        done.write_text(json.dumps(record))
    calls.clear()
    _run(tmp_path, tmp_path / "a", calls)
    assert calls == []


def _training_stages(calls):
    """A shared stage that trains (checkpoints beside its model, its result names its folder) and a run's own
    stage that records a path inside its run."""

    def train(ctx, out):
        calls.append("train")
        train_dir = out / "train/text-to-flow"  # as cogrobot.rundir.TrainDir lays a training out
        (train_dir / "checkpoints/step-1").mkdir(parents=True, exist_ok=True)
        (train_dir / "checkpoints/step-1/state.json").write_text("{}")
        (train_dir / "model").mkdir(exist_ok=True)
        (train_dir / "model/weights.bin").write_text("weights")
        (out / "latents").mkdir(exist_ok=True)  # a folder of that name outside a training is output like any
        (out / "latents/table.bin").write_text("table")
        # absolute, as `cogrobot ablate --out` makes them
        return {"dir": os.path.abspath(train_dir), "model": os.path.abspath(train_dir / "model")}

    def video(ctx, out):
        calls.append("video")
        assert (Path(ctx.results["train"]["model"]) / "weights.bin").is_file(), "reads the result's path"
        (ctx.run.root / "samples.txt").write_text("samples")
        return {"samples": os.path.abspath(ctx.run.root / "samples.txt")}

    return [Stage("train", train, reads=("seed",), shared=True), Stage("video", video, reads=())]


def test_deleted_checkpoints_do_not_redo_a_finished_training(tmp_path):
    """Checkpoints are resume state: deleting them to free disk keeps the stage (its model/ is checked); a record
    written while checkpoints were still listed is reused too."""
    import shutil

    calls, logs = [], []
    ctx = run_pipeline(cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=_training_stages(calls),
                       log=logs.append)  # fmt: skip
    out = ctx.outputs["train"]
    record = json.loads((out / "done.json").read_text())
    names = list(record["outputs"])
    assert [n for n in names if "/checkpoints/" in n] == [] and any("/model/weights.bin" in n for n in names)
    assert any(n.endswith("/latents/table.bin") for n in names)
    for done in (out / "done.json", tmp_path / "a/stages/train/done.json"):  # as records were before
        old = json.loads(done.read_text())
        old["outputs"][str(out / "train/text-to-flow/checkpoints/step-1/state.json")] = {"size": 2}
        done.write_text(json.dumps(old))
    shutil.rmtree(out / "train/text-to-flow/checkpoints")
    calls.clear()
    run_pipeline(cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=_training_stages(calls),
                 log=logs.append)  # fmt: skip
    assert calls == [], logs
    (out / "latents/table.bin").unlink()  # not a training's latents: checked
    calls.clear()
    run_pipeline(cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=_training_stages(calls),
                 log=logs.append)  # fmt: skip
    assert calls == ["train", "video"]
    (out / "train/text-to-flow/model/weights.bin").unlink()  # the result itself is still checked
    calls.clear()
    run_pipeline(cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=_training_stages(calls),
                 log=logs.append)  # fmt: skip
    assert calls == ["train", "video"]


@pytest.mark.parametrize("legacy", [False, True])
def test_a_project_moved_as_a_whole_reuses_every_stage_where_it_is_now(tmp_path, monkeypatch, legacy):
    """Records name absolute paths (a shared cache lies outside the run): moved with the project (or read through
    another path to it, as a worktree whose runs/ links here), they are read where they are now, not recomputed.
    ``legacy``: records as written before session 14, whose ``path`` was relative to where the run started."""
    import shutil

    calls = []
    first, second = tmp_path / "first", tmp_path / "second"
    first.mkdir()
    monkeypatch.chdir(first)  # the project's config names its output folder relative to it, as configs/*.yaml do
    config = load_config(None, sets=["output_dir=runs"])
    run_pipeline(config, "runs/a", registry=get_registry(), stages=_training_stages(calls), log=lambda m: None)
    assert calls == ["train", "video"]
    if legacy:  # the shared stage's records, as the results15 runs' prepare and autoencoder records are: a relative
        # path, absolute output names (a run's own stages then recorded relative results, which move by themselves)
        for done in (first / "runs/cache").glob("*/done.json"), [first / "runs/a/stages/train/done.json"]:
            for d in done:
                record = json.loads(d.read_text())
                record["path"] = "./" + os.path.relpath(record["path"], first)
                d.write_text(json.dumps(record))
    shutil.move(first, second)
    monkeypatch.chdir(second)
    calls.clear()
    logs = []
    ctx = run_pipeline(config, "runs/a", registry=get_registry(), stages=_training_stages(calls), log=logs.append)
    assert calls == [], logs
    assert ctx.results["train"]["model"].startswith(str(second)), ctx.results["train"]
    assert ctx.results["video"]["samples"] == str(second / "runs/a/samples.txt")
    for done in (second / "runs/a/stages/train/done.json", second / "runs/a/stages/video/done.json"):
        assert str(first) not in done.read_text(), "the run's records now say where the outputs are"


def test_a_run_whose_copy_of_a_shared_record_is_stale_reuses_the_cache_by_its_own_record(tmp_path):
    """A later run that resumed a shared training rewrites its small files (run.yaml, summary.json) and the cache's
    record; an earlier run's copy of that record is then stale: the cache's own record lets the stage be reused,
    but this run's later stages read the cache as it was, so they are recomputed."""
    calls, logs = [], []
    ctx = run_pipeline(cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=_training_stages(calls),
                       log=logs.append)  # fmt: skip
    summary = ctx.outputs["train"] / "summary.json"
    summary.write_text('{"steps": 800}')
    cache_record = ctx.outputs["train"] / "done.json"
    record = json.loads(cache_record.read_text())
    record["outputs"][str(summary)] = {"size": summary.stat().st_size}  # as the later run recorded it
    cache_record.write_text(json.dumps(record))
    copy = tmp_path / "a/stages/train/done.json"
    stale = json.loads(copy.read_text())
    stale["outputs"][str(summary)] = {"size": 3}  # as this run recorded it before
    copy.write_text(json.dumps(stale))
    calls.clear()
    run_pipeline(cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=_training_stages(calls),
                 log=logs.append)  # fmt: skip
    assert calls == ["video"], logs
    assert any(m.startswith("[train] reused from the cache's record, changed since this run's") for m in logs)
    calls.clear()
    run_pipeline(cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=_training_stages(calls),
                 log=logs.append)  # fmt: skip
    assert calls == [], "the run's records were brought up to date"
    summary.write_text('{"steps": 8000}')  # changed since either record: recomputed, and the log says why
    calls.clear()
    logs.clear()
    run_pipeline(cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=_training_stages(calls),
                 log=logs.append)  # fmt: skip
    assert calls == ["train", "video"] and f"[train] not reused: {summary} changed since it was made" in " ".join(logs)


def test_a_training_restarts_when_a_stage_before_it_ran_again_and_resumes_when_killed(tmp_path, monkeypatch):
    """A training stage run again because its inputs were remade starts over: resuming would find its old
    checkpoints at the last step and approve weights made from the old inputs. A killed one resumes."""
    import shutil

    from cogrobot.experiment import stages as stages_module
    from cogrobot.rundir import RunDir
    from cogrobot.train import tasks as tasks_module

    seen = []

    def fake_train(task, assembler, run, data_dir, resume=False, log=print):  # the Trainer, as far as stages see it
        seen.append(resume)
        ck = run.training(task).checkpoints / "step-00000010"
        ck.mkdir(parents=True, exist_ok=True)
        (ck / "state.json").write_text("{}")
        if fail[0]:
            fail[0] = False
            raise RuntimeError("killed")
        return {"steps": 10}

    fail = [False]
    monkeypatch.setattr(tasks_module, "train", fake_train)
    stages = [
        Stage("prepare", lambda ctx, out: {"out": str(out)}, reads=("seed",), shared=True),
        Stage("flow", lambda ctx, out: stages_module._train("text-to-flow", ctx, RunDir(out)), reads=(), shared=True),
    ]
    logs = []

    def run():
        return run_pipeline(cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=stages, log=logs.append)

    ctx = run()
    assert seen == [False]
    shutil.rmtree(ctx.outputs["prepare"])  # its output gone: remade, so the training after it starts over
    run()
    assert seen == [False, False] and any("an earlier stage ran again: starting over" in m for m in logs), logs
    shutil.rmtree(ctx.outputs["prepare"])
    fail[0] = True
    with pytest.raises(RuntimeError, match="killed"):
        run()
    run()  # the killed training resumes: its checkpoints were made from today's inputs
    assert seen == [False, False, False, True]


def test_plan_says_what_a_run_would_do_and_writes_nothing(tmp_path):
    calls, logs = [], []
    fresh = tmp_path / "fresh"
    ctx = run_pipeline(cfg(tmp_path), fresh, registry=get_registry(), stages=make_stages(calls), plan=True,
                       log=logs.append)  # fmt: skip
    assert calls == [] and not fresh.exists() and not (tmp_path / "cache").exists(), "nothing run, nothing written"
    assert ctx.plan == {"data": "run", "train": "run", "score": "run"}
    assert "[train] would run (after data)" in logs and "[data] would run (no record of its key)" in logs
    _run(tmp_path, tmp_path / "a", calls)
    records = {p: p.read_bytes() for p in (tmp_path / "a").rglob("done.json")}
    calls.clear()
    ctx = run_pipeline(cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=make_stages(calls), plan=True,
                       log=lambda m: None)  # fmt: skip
    assert calls == [] and set(ctx.plan.values()) == {"reused"}
    assert {p: p.read_bytes() for p in (tmp_path / "a").rglob("done.json")} == records
    planned = set()  # a job of several runs (an ablation): the shared stage the first would make, the next reuses
    first = run_pipeline(cfg(tmp_path, "seed=5"), tmp_path / "p1", registry=get_registry(), stages=make_stages(calls),
                         plan=True, planned=planned, log=lambda m: None)  # fmt: skip
    second = run_pipeline(cfg(tmp_path, "seed=5", "conditioner.type=none"), tmp_path / "p2", registry=get_registry(),
                          stages=make_stages(calls), plan=True, planned=planned, log=lambda m: None)  # fmt: skip
    assert first.plan["data"] == "run" and second.plan == {"data": "reused", "train": "run", "score": "run"}
    other = cfg(tmp_path, "seed=3")  # another config in that folder: refused as a run would be
    with pytest.raises(Exception, match="holds a run of a different config"):
        run_pipeline(other, tmp_path / "a", registry=get_registry(), stages=make_stages(calls), plan=True)


def test_a_field_added_later_keeps_old_runs_their_digest_at_its_old_behaviour():
    """train.export came after runs were made: at 'best' (what those runs did) a config digests as one without the
    field, so finished runs and caches stay reused; at 'last' it is another config."""
    import hashlib

    from cogrobot.config.run import without_added
    from cogrobot.experiment.stages import _train_fingerprint

    new = load_config(None)
    assert new.train.export == "best"
    data = new.model_dump(mode="json")
    del data["train"]["export"]  # the config as it was dumped before the field existed
    old = hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]
    assert new.digest() == old and without_added(new.model_dump(mode="json")) == data
    last = load_config(None, sets=["train.export=last"])
    assert last.digest() != new.digest() and last.digest("train") != new.digest("train")
    assert _train_fingerprint("text-to-flow", last) != _train_fingerprint("text-to-flow", new)
    section = new.train.for_task("text-to-flow").model_dump(mode="json")
    del section["export"]  # the fingerprint of a training made before the field
    kept = {k: v for k, v in section.items() if k not in stages_bookkeeping()}
    assert (
        _train_fingerprint("text-to-flow", new)
        == hashlib.sha256(json.dumps(kept, sort_keys=True).encode()).hexdigest()[:16]
    )


def test_the_sampling_steps_key_a_generator_training_only_when_held_out_scores_pick_its_weights():
    """With train.eval_every the exported weights are the best-scoring ones, scored at the run's sampling steps
    (text-to-flow: flow_steps): other steps may pick other weights, so they redo the training; without it the
    steps only change the evaluation, and the trained models stay reused."""
    from cogrobot.experiment.stages import _train_fingerprint

    def prints(*sets):
        c = load_config(None, sets=list(sets))
        return _train_fingerprint("text-to-flow", c), _train_fingerprint("flow-to-video", c)

    assert prints("sampling.flow_steps=1") == prints("sampling.flow_steps=4")  # eval_every 0: not read
    scored = ("train.eval_every=100",)
    flow_1, video_1 = prints(*scored, "sampling.flow_steps=1", "sampling.steps=10")
    flow_4, video_4 = prints(*scored, "sampling.flow_steps=4", "sampling.steps=10")
    assert flow_1 != flow_4 and video_1 == video_4  # the video is scored at `steps`
    assert prints(*scored, "sampling.flow_steps=1", "sampling.steps=6")[1] != video_1


def stages_bookkeeping():
    from cogrobot.experiment.stages import _BOOKKEEPING

    return _BOOKKEEPING


def test_a_run_made_while_an_added_field_was_still_hashed_is_reused(tmp_path):
    """Runs made after a field came and before its ADDED_FIELDS entry recorded digests with the field in: they are
    matched too (their run directory and every stage record), not refused or recomputed."""
    from cogrobot.config.run import raw_digests

    def stages(calls):
        made = make_stages(calls)
        made[1] = Stage("train", made[1].run, reads=("train",), shared=True)  # a stage whose key hashes train
        return made

    def run(calls, logs):
        return run_pipeline(
            cfg(tmp_path), tmp_path / "a", registry=get_registry(), stages=stages(calls), log=logs.append
        )

    assert len(cfg(tmp_path).digests()) == 2, "train.export at best: two digests, or this test checks nothing"
    calls, logs = [], []
    with raw_digests():  # as the code between the field and its entry digested
        run(calls, logs)
    assert calls == ["data", "train", "score"]
    calls.clear()
    ctx = run(calls, logs)
    assert calls == [], logs
    assert ctx.outputs["train"].is_dir(), "the shared stage read from the cache folder of its raw key"
