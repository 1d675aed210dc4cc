"""prepare_dataset + the dataset and the trainer's loader over it: layout, reuse, resume, bad inputs, low-motion
filter, determinism."""

import json
import shutil

import h5py
import numpy as np
import pytest
import torch

from cogrobot.core import DataError
from cogrobot.data.dataset import PreparedDataset
from cogrobot.data.episodes import write_episode
from cogrobot.data.flowviz import video_to_flow
from cogrobot.data.hashing import json_digest
from cogrobot.data.prepare import prepare_dataset as _prepare
from cogrobot.data.store import load_normalizer, open_split, read_manifest
from cogrobot.data.synthetic import synthetic_episode
from cogrobot.plugins.flow_opencv import DISFlow
from cogrobot.train.data import IndexedLoaderFactory

SIZE = 32
CFG = {"size": SIZE, "workers": 1, "val_fraction": 0.25}


def prepare_dataset(episodes, out, data, flow=None, **kw):
    """prepare_dataset with a fresh DIS estimator (the default flow of a run) unless one is given."""
    return _prepare(episodes, out, data, DISFlow() if flow is None else flow, **kw)


def _episodes(folder, n=4, steps=45):
    for i in range(n):
        ep = synthetic_episode(
            steps=steps, size=48, velocity=(1.0 + 0.25 * i, 0.5), seed=i, instruction=f"task {i % 2}"
        )
        write_episode(folder / f"ep{i}.hdf5", ep)
    return folder


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    root = tmp_path_factory.mktemp("prep")
    eps = _episodes(root / "eps")
    summary = prepare_dataset(eps, root / "out", CFG, progress=False)
    return eps, root / "out", summary


def test_layout_and_summary(prepared):
    eps, out, summary = prepared
    assert summary["episodes"] == 4 and summary["bad_episodes"] == 0 and not summary["reused"]
    m = read_manifest(out)
    train, val = m["splits"]["train"], m["splits"]["val"]
    assert len(val["episodes"]) == 1 and len(train["episodes"]) == 3
    assert not set(val["episodes"]) & set(train["episodes"])  # split by episode
    # 45 steps, span 33: train starts 0,4,8,12 (stride 4) -> 4 clips/episode; val stride 16 -> 0 only
    assert summary["clips"] == {"train": 12, "val": 1} and train["clips"] == 12
    a = open_split(out, "train")
    assert a["frames"].shape == (12, 17, SIZE, SIZE, 3) and a["frames"].dtype == np.uint8
    assert isinstance(a["frames"], np.memmap)
    assert a["flow_video"].shape == (12, 17, SIZE, SIZE, 3) and (a["flow_video"][:, 0] == 255).all()
    np.testing.assert_array_equal(a["first_frame"], a["frames"][:, 0])
    assert sorted(set(a["start"].tolist())) == [0, 4, 8, 12]
    assert m["instructions"] == ["task 0", "task 1"]
    assert m["params"]["data"]["stride"] == 4 and m["params"]["flow"]["type"] == "dis"
    assert len(m["content_hash"]) == 64


def test_decoded_flow_matches_known_motion(prepared):
    """The square moves (1+0.25k, 0.5) px a step at 48 px = (1+0.25k, 0.5) * 32/48 at 32 px."""
    _, out, _ = prepared
    m, a = read_manifest(out), open_split(out, "train")
    norm = load_normalizer(out)
    i = 0
    ep = m["splits"]["train"]["episodes"][int(a["episode_index"][i])]
    k = int(ep[-1])
    flow = norm.decode(np.asarray(a["flow_video"][i]))  # (16, S, S, 2)
    last = flow[-1]  # 32 steps of motion
    moving = np.linalg.norm(last, axis=-1) > 0.5 * np.linalg.norm(last, axis=-1).max()
    expect = np.array([1.0 + 0.25 * k, 0.5]) * 2 * 16 * SIZE / 48  # interval 2, 16 frames
    est = np.median(last[moving], axis=0)
    assert np.linalg.norm(est - np.minimum(expect, norm.max_mag)) < 0.35 * np.linalg.norm(expect)


def test_reuse_and_resume(prepared, tmp_path):
    eps, out, summary = prepared
    again = prepare_dataset(eps, out, CFG, progress=False)
    assert again["reused"] and again["content_hash"] == summary["content_hash"]
    # Interrupted run: shards of two episodes exist, no manifest. The resumed run computes the rest.
    fresh = tmp_path / "out"
    prepare_dataset(eps, fresh, CFG, progress=False)
    (fresh / "manifest.json").unlink()
    shards = sorted(p for p in (fresh / "work").iterdir() if not p.name.startswith("."))
    assert len(shards) == 4 and all((s / "meta.json").is_file() for s in shards)
    for s in shards[:2]:
        shutil.rmtree(s)
    resumed = prepare_dataset(eps, fresh, CFG, progress=False)
    assert resumed["reused_shards"] == 2 and not resumed["reused"]
    assert resumed["content_hash"] == summary["content_hash"]
    # A different parameter is not mistaken for the old result.
    other = prepare_dataset(eps, fresh, {**CFG, "min_motion": 1000.0}, progress=False)
    assert other["clips"] == {"train": 0, "val": 0} and other["filtered_low_motion"] == {"train": 12, "val": 1}
    with pytest.raises(DataError, match="has 0 samples"):
        IndexedLoaderFactory(PreparedDataset(fresh, "train"), 4, seed=0)


@pytest.mark.parametrize("algo", ["sha1", None])  # None: a manifest from before inputs_algo (sha256)
def test_manifest_hashed_with_an_older_algorithm_is_still_reused(prepared, tmp_path, algo):
    """Datasets prepared when input files were hashed with sha1 (or sha256) are still recognised, and changes too."""
    from cogrobot.data.hashing import hash_files

    eps, out, summary = prepared
    old = tmp_path / "out"
    shutil.copytree(out, old)
    m = json.loads((old / "manifest.json").read_text())
    assert m["inputs_algo"] == "xxh3_128" and all(len(h) == 32 for h in m["inputs"].values())
    m["inputs"] = {n: hash_files([eps / f"{n}.hdf5"], algo or "sha256") for n in m["inputs"]}
    m["inputs_hash"] = json_digest(m["inputs"])
    m.pop("inputs_algo") if algo is None else m.update(inputs_algo=algo)
    (old / "manifest.json").write_text(json.dumps(m))
    again = prepare_dataset(eps, old, CFG, progress=False)
    assert again["reused"] and again["content_hash"] == summary["content_hash"]
    changed = tmp_path / "eps"
    shutil.copytree(eps, changed)
    write_episode(changed / "ep0.hdf5", synthetic_episode(steps=45, size=48, velocity=(3.0, 0.0), seed=9))
    assert not prepare_dataset(changed, old, CFG, progress=False)["reused"]
    assert read_manifest(old)["inputs_algo"] == "xxh3_128"  # new work is hashed the current way


def test_two_workers_same_result(prepared, tmp_path, monkeypatch):
    eps, _, summary = prepared
    two = prepare_dataset(eps, tmp_path / "out", {**CFG, "workers": 2}, progress=False)  # threads (DIS is GIL-free)
    assert two["content_hash"] == summary["content_hash"]
    from cogrobot.plugins.flow_opencv import DISFlow

    monkeypatch.setattr(DISFlow, "gil_free", False)  # as for a torch estimator: a pool of worker processes
    procs = prepare_dataset(eps, tmp_path / "procs", {**CFG, "workers": 2}, progress=False)
    assert procs["content_hash"] == summary["content_hash"]
    for split in ("train", "val"):
        a, b = open_split(tmp_path / "out", split), open_split(tmp_path / "procs", split)
        for name in a:
            np.testing.assert_array_equal(a[name], b[name])


def test_low_motion_filter_counts(tmp_path):
    eps = _episodes(tmp_path / "eps", n=2)
    still = synthetic_episode(steps=45, size=48, velocity=(0.0, 0.0), seed=9)
    write_episode(eps / "still.hdf5", still)
    s = prepare_dataset(eps, tmp_path / "out", {**CFG, "val_fraction": 0.0}, progress=False)
    assert s["filtered_low_motion"]["train"] == 4 and s["clips"]["train"] == 8
    assert "still" not in read_manifest(tmp_path / "out")["splits"]["train"]["episodes"]


def test_an_empty_validation_split_is_said(tmp_path, prepared):
    one = _episodes(tmp_path / "one", n=1)
    s = prepare_dataset(one, tmp_path / "out", CFG, progress=False)
    assert s["clips"]["val"] == 0 and len(s["warnings"]) == 1
    assert "validation split has 0 clips: 1 usable episode cannot be split" in s["warnings"][0]
    assert prepared[2]["warnings"] == []  # four episodes: nothing to say


def test_prune_removes_the_shards_of_other_settings(tmp_path):
    """Issue 16 item 18: work/ keeps every parameter set's shards until --prune."""
    eps = _episodes(tmp_path / "eps", n=2)
    out = tmp_path / "out"
    prepare_dataset(eps, out, CFG, progress=False)
    first = {d.name for d in (out / "work").iterdir()}
    s = prepare_dataset(eps, out, {**CFG, "size": 16}, progress=False)  # another size: new shards beside the old
    assert "pruned" not in s and len(list((out / "work").iterdir())) == 2 * len(first)
    again = prepare_dataset(eps, out, {**CFG, "size": 16}, progress=False, prune=True)  # reused, then pruned
    assert again["reused"] and again["pruned"]["folders"] == len(first) and again["pruned"]["bytes"] > 0
    kept = {d.name for d in (out / "work").iterdir()}
    assert kept == set(read_manifest(out)["shards"]) and not kept & first
    assert len(PreparedDataset(out, "train")) == s["clips"]["train"]  # the dataset still reads


def test_bad_episodes_skipped_and_counted(tmp_path):
    eps = _episodes(tmp_path / "eps", n=2)
    write_episode(eps / "short.hdf5", synthetic_episode(steps=10, size=48))
    nan = synthetic_episode(steps=45, size=48)
    write_episode(eps / "nan.hdf5", nan)
    with h5py.File(eps / "nan.hdf5", "a") as f:
        f["action"][5, 0] = np.inf
    (eps / "trunc.hdf5").write_bytes((eps / "ep0.hdf5").read_bytes()[:3000])
    s = prepare_dataset(eps, tmp_path / "out", {**CFG, "val_fraction": 0.0}, progress=False)
    errors = {b["episode"]: b["error"] for b in s["bad"]}
    assert s["bad_episodes"] == 3 and set(errors) == {"short", "nan", "trunc"}
    assert "shorter than one clip" in errors["short"] and "NaN or infinite" in errors["nan"]
    assert "trunc.hdf5" in errors["trunc"] and s["clips"]["train"] == 8
    before = (tmp_path / "out" / "manifest.json").read_bytes()
    with pytest.raises(DataError, match=r"(short|nan|trunc)\.hdf5"):
        prepare_dataset(eps, tmp_path / "out", {**CFG, "val_fraction": 0.0, "strict": True, "size": 24}, progress=False)
    assert (tmp_path / "out" / "manifest.json").read_bytes() == before  # nothing prepared was damaged
    with pytest.raises(DataError, match="unknown camera 'wrist'"):
        prepare_dataset(eps / "ep0.hdf5", tmp_path / "o2", {**CFG, "camera": "wrist"}, progress=False)


def test_dataset_items(prepared):
    _, out, _ = prepared
    ds = PreparedDataset(out, "train")
    item = ds[3]
    assert item["first_frame"].shape == (3, SIZE, SIZE) and item["video"].shape == (17, 3, SIZE, SIZE)
    assert item["flow_video"].shape == (17, 3, SIZE, SIZE) and item["video"].dtype == torch.float32
    assert -1 <= float(item["video"].min()) and float(item["video"].max()) <= 1
    assert torch.equal(item["first_frame"], item["video"][0])
    assert torch.all(item["flow_video"][0] == 1.0)  # white frame
    assert item["instruction"] in ("task 0", "task 1") and item["episode"].startswith("ep")
    flow = video_to_flow(item["flow_video"][None], item["flow_max_mag"], ds.normalizer["gamma"])
    assert flow.shape == (1, 16, 2, SIZE, SIZE)


def _order(batches):
    return [b["start"].tolist() + [hash(tuple(b["episode"]))] for b in batches]


def test_loader_deterministic_and_resumable(prepared):
    """The trainer's loader over a prepared split: the order is a function of (seed, epoch), the same with loader
    worker processes, and resuming at (epoch, step) continues it."""
    _, out, _ = prepared
    ds = PreparedDataset(out, "train")  # 12 clips: 3 global batches of 4
    a = IndexedLoaderFactory(ds, 4, seed=3)
    e0, e1 = _order(a(0)), _order(a(1))
    assert len(a) == 3 and len(e0) == 3 and e0 != e1
    assert _order(a(0)) == e0  # a function of (seed, epoch), not of what ran before
    assert _order(IndexedLoaderFactory(ds, 4, seed=3, num_workers=2)(0)) == e0  # worker processes: same batches
    assert _order(a(1, start=1)) == e1[1:]  # resumed at epoch 1, step 1
    assert _order(IndexedLoaderFactory(ds, 4, seed=4)(0)) != e0
    plain = IndexedLoaderFactory(ds, 4, seed=3, shuffle=False)
    assert [b["start"].tolist() for b in plain(0)] == [ds.arrays["start"][i : i + 4].tolist() for i in (0, 4, 8)]


def test_loader_ranks_take_disjoint_shares_of_each_global_batch(prepared):
    _, out, _ = prepared
    ds = PreparedDataset(out, "train")
    one = IndexedLoaderFactory(ds, 6, seed=1, collate=list)  # 2 global batches of 6
    whole = [[(x["episode"], x["start"]) for x in b] for b in one(0)]
    ranks = [[[(x["episode"], x["start"]) for x in b] for b in one(0, rank=r, world_size=3)] for r in range(3)]
    assert all(len(r) == 2 and all(len(b) == 2 for b in r) for r in ranks)
    for step, batch in enumerate(whole):
        shares = [set(r[step]) for r in ranks]
        assert sum(map(len, shares)) == len(set().union(*shares)) == 6  # disjoint
        assert set().union(*shares) == set(batch)  # together: the 1-process run's batch
    # drop_last: 12 clips in global batches of 5 give 2 steps; the last 2 clips are not used in this epoch
    assert len(IndexedLoaderFactory(ds, 5, seed=1)) == 2 and all(
        len(b["start"]) == 5 for b in IndexedLoaderFactory(ds, 5, seed=1)(0)
    )


def test_percentile_of_counts_is_np_percentile_of_the_values_it_counts():
    """The dataset normaliser's percentile: from a histogram of magnitude codes, as np.percentile of the values."""
    from cogrobot.data.clips import percentile_of_counts

    rng = np.random.default_rng(0)
    for values in (rng.integers(0, 700, 5000), np.array([3]), np.array([0, 0, 9]), rng.geometric(0.01, 999)):
        counts = np.bincount(values, minlength=1 << 16)
        for q in (0, 37.5, 95, 99, 100):
            assert percentile_of_counts(counts, q) == pytest.approx(np.percentile(values, q), abs=1e-9)
    with pytest.raises(ValueError, match="empty"):
        percentile_of_counts(np.zeros(8, np.int64), 50)


def test_presets_and_clip_geometry():
    from cogrobot.config.data import DataConfig
    from cogrobot.data.clips import clip_starts, split_episodes

    assert (DataConfig(preset="robotwin").stride, DataConfig(preset="robotwin").interval) == (1, 4)
    assert (DataConfig(preset="rdt").stride, DataConfig(preset="rdt").interval) == (4, 2)
    assert DataConfig(preset="realman", stride=3).stride == 3 and DataConfig().val_stride == 16
    assert DataConfig(preset="robotwin").span == 65
    assert clip_starts(45, 17, 2, 4) == [0, 4, 8, 12] and clip_starts(32, 17, 2, 4) == []
    names = [f"ep{i}" for i in range(10)]
    a = split_episodes(names, 0.2, seed=1)
    assert a == split_episodes(list(reversed(names)), 0.2, seed=1)  # depends on names, not order
    assert sum(v == "val" for v in a.values()) == 2 and a != split_episodes(names, 0.2, seed=2)


def test_per_clip_normaliser_and_run_config_sections(prepared, tmp_path):
    from cogrobot.config import load_config
    from cogrobot.registry import get_registry

    eps, _, _ = prepared
    config = load_config(sets=["data.normalize=clip", f"data.size={SIZE}", "data.workers=1"], types={"flow": "dis"})
    flow = get_registry().build("flow", config.flow.type, config.flow.params)  # as the CLI and a run build it
    prepare_dataset(eps, tmp_path / "out", config.data, flow, progress=False)
    m = read_manifest(tmp_path / "out")
    assert m["normalizer"]["mode"] == "clip" and m["params"]["flow"] == {
        "type": "dis",
        "preset": "medium",
        "threads": 1,
    }
    a = open_split(tmp_path / "out", "train")
    scales = np.asarray(a["max_mag"])
    assert len(set(scales.tolist())) > 1
    i = int(np.argmax(scales))
    flow = video_to_flow(np.asarray(a["flow_video"][i]), float(scales[i]), m["normalizer"]["gamma"])
    assert np.linalg.norm(flow, axis=-1).max() == pytest.approx(scales[i], rel=0.02)


def test_missing_raft_weights_fail_before_any_work(prepared, tmp_path):
    """The CLI builds the estimator before prepare starts: a missing weights file is one line and writes nothing."""
    from click.testing import CliRunner

    from cogrobot.cli import main

    eps, _, _ = prepared
    res = CliRunner().invoke(
        main, ["data", "prepare", str(eps), "--out", str(tmp_path / "out"), "--flow", "raft-small"]
    )
    assert res.exit_code == 2 and "needs local weights" in res.output
    assert not (tmp_path / "out").exists()
    with pytest.raises(TypeError, match="takes a built FlowEstimator"):
        _prepare(eps, tmp_path / "out", CFG, "dis", progress=False)


def test_each_worker_thread_gets_its_own_estimator():
    """The first thread uses the estimator given; every other builds a copy from its config alone."""
    from concurrent.futures import ThreadPoolExecutor

    from cogrobot.data.flow_stage import FlowStage

    given = DISFlow({"preset": "fast"})
    stage = FlowStage(given)
    mine = stage.estimator()
    with ThreadPoolExecutor(2) as pool:
        others = list(pool.map(lambda _: stage.estimator(), range(2)))
    assert mine is given and stage.estimator() is given  # the same thread asks again: the same one
    assert all(o is not given and type(o) is DISFlow and o.config == given.config for o in others)


def test_killed_prepare_resumes(prepared, tmp_path):
    """SIGKILL a prepare after its first shard; the next run reuses that shard and ends as a clean run does."""
    import os
    import signal
    import subprocess
    import sys
    import time

    eps, _, summary = prepared
    out = tmp_path / "out"
    code = (
        f"from cogrobot.data.prepare import prepare_dataset\n"
        f"from cogrobot.plugins.flow_opencv import DISFlow\n"
        f"prepare_dataset({str(eps)!r}, {str(out)!r}, {CFG!r}, DISFlow(), progress=False)\n"
    )

    def finished_shards() -> int:  # shards renamed into place; not the hidden temp folders they are built in
        return sum(1 for m in (out / "work").glob("*/meta.json") if not m.parent.name.startswith("."))

    proc = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.time() + 120
    while not finished_shards() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = finished_shards()
    if done_before == 4 and (out / "manifest.json").exists():
        pytest.skip("the run finished before it could be killed")
    assert not (out / "manifest.json").exists() and done_before >= 1
    resumed = prepare_dataset(eps, out, CFG, progress=False)
    assert resumed["reused_shards"] >= done_before and resumed["content_hash"] == summary["content_hash"]
    assert not list(out.glob(".staging-*")) and not list((out / "work").glob(".*.tmp"))


@pytest.mark.parametrize("mode", ["pwritev", "short", "none"])
def test_pwritev_writes_the_views_in_order(tmp_path, monkeypatch, mode):
    """Stage 2 writes clip frames straight from the shard's frames; short writes and systems without pwritev too."""
    import os

    from cogrobot.data import write_stage

    views = [memoryview(np.full(n, i, np.uint8)).cast("B") for i, n in enumerate((5, 3, 7, 1), start=1)]
    if mode == "short":
        real = os.pwritev
        monkeypatch.setattr(os, "pwritev", lambda fd, bufs, off: real(fd, bufs[:2], off))  # stops after 8 bytes
    elif mode == "none":
        monkeypatch.delattr(os, "pwritev")
    path = tmp_path / "rows.bin"
    path.write_bytes(b"\0" * 20)
    fd = os.open(path, os.O_WRONLY)
    try:
        write_stage._pwritev(fd, views, 2)
    finally:
        os.close(fd)
    assert path.read_bytes() == b"\0\0" + b"".join(bytes(v) for v in views) + b"\0\0"


def test_error_in_the_one_worker_helper_is_raised_and_leaves_no_shard(tmp_path, monkeypatch):
    """With one worker a helper thread writes each clip's shard rows; its failure fails the episode, cleanly."""
    from cogrobot.data import flow_stage

    eps = _episodes(tmp_path / "eps", n=1)
    calls = []

    def broken(**kw):
        calls.append(1)
        if len(calls) == 2:
            raise OSError("disk full (simulated)")
        return 1.0

    monkeypatch.setattr(flow_stage, "motion_of", broken)
    with pytest.raises(OSError, match="disk full"):
        prepare_dataset(eps, tmp_path / "out", {**CFG, "val_fraction": 0.0}, progress=False)
    assert not [p for p in (tmp_path / "out" / "work").iterdir() if not p.name.startswith(".")]  # no finished shard
    monkeypatch.undo()
    assert prepare_dataset(eps, tmp_path / "out", {**CFG, "val_fraction": 0.0}, progress=False)["clips"]["train"] == 4
