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
