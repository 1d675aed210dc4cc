"""Run stages: reuse by key, shared cache across runs, redo downstream on change, resume after a crash."""

import json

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
