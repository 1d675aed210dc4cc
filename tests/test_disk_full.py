"""A full disk (ENOSPC) or quota (EDQUOT) during ``data import`` and ``data prepare``: one line naming the path
that ran out of space, exit code 2, no temp files left, finished outputs intact (issue 16 item 10).

The full disk is simulated by an injected ``OSError(ENOSPC)`` at a write call, raised as ``write()`` raises
it: after part of the data is written and without a file name.
"""

from __future__ import annotations

import errno
import json
import os
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cogrobot.cli import main
from cogrobot.data.episodes import read_episode, write_episode
from cogrobot.data.shards import shard_done
from cogrobot.data.synthetic import synthetic_episode

NO_SPACE = "no space left on device"


def _run(*args) -> tuple[int, str]:
    res = CliRunner().invoke(main, [str(a) for a in args])
    if res.exception is not None and not isinstance(res.exception, SystemExit):  # a traceback, not a message
        return res.exit_code, f"{res.output}\nTraceback: {res.exception!r}"
    return res.exit_code, res.output


def _error_line(out: str) -> str:
    """The CLI's error: one line, the last one (progress bars before it end with carriage returns)."""
    assert "Traceback" not in out and "OSError" not in out, out
    assert out.endswith("\n") and out.count("error: ") == 1, out
    line = out[out.index("error: ") :]
    assert line.count("\n") == 1, out
    return line.strip()


def _full_disk(code: int = errno.ENOSPC) -> OSError:
    return OSError(code, os.strerror(code))  # as write() raises it: no file name


def _temp_files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.name.endswith(".tmp") or ".staging-" in p.name)


# -- data import ----------------------------------------------------------------------------------------------
def _episodes(folder: Path, n: int = 3) -> Path:
    for i in range(n):
        write_episode(folder / f"ep{i}.hdf5", synthetic_episode(steps=40, size=32, seed=i, instruction="push"))
    return folder


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT])
def test_import_on_a_full_disk(tmp_path, monkeypatch, code):
    import cogrobot.data.episodes as episodes
    import cogrobot.io as io

    src = _episodes(tmp_path / "src")
    out = tmp_path / "eps"
    atomic_path, calls = io.atomic_path, []

    @contextmanager
    def failing(path):  # the second episode file runs out of space once its temp file is written
        with atomic_path(path) as tmp:
            yield tmp
            calls.append(path)
            if len(calls) == 2:
                raise _full_disk(code)

    for module in (io, episodes):
        monkeypatch.setattr(module, "atomic_path", failing, raising=False)
    status, text = _run("data", "import", src, "--format", "aloha-hdf5", "--out", out)
    line = _error_line(text)
    assert status == 2
    assert line.startswith(f"error: {out / 'ep1.hdf5'}: {os.strerror(code).lower()}"), line
    assert _temp_files(out) == [] and sorted(os.listdir(out)) == ["ep0.hdf5"]  # the finished one stays, whole
    assert len(read_episode(out / "ep0.hdf5")) == 40


def test_unhandled_full_disk_error_is_still_one_line(tmp_path, monkeypatch):
    import cogrobot.data.importers as importers

    def failing(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "/mnt/full/x.hdf5")

    monkeypatch.setattr(importers, "import_episodes", failing)
    status, text = _run("data", "import", tmp_path, "--format", "aloha-hdf5", "--out", tmp_path / "o")
    assert status == 2 and _error_line(text).startswith(f"error: /mnt/full/x.hdf5: {NO_SPACE}")


# -- data prepare ---------------------------------------------------------------------------------------------
def _prepare(src: Path, out: Path, workers: int = 1, *sets: str) -> tuple[int, str]:
    args = ["data", "prepare", src, "--out", out, "--size", "16", "--workers", workers, "--flow", "farneback"]
    return _run(*args, "--set", "data.val_fraction=0.34", *[a for s in sets for a in ("--set", s)])


def _shards(out: Path) -> list[Path]:
    return sorted(p for p in (out / "work").iterdir() if not p.name.startswith("."))


@pytest.mark.parametrize("workers", [1, 2])
def test_prepare_runs_out_of_space_writing_a_shard(tmp_path, monkeypatch, workers):
    import cogrobot.data.flow_stage as flow_stage

    src, out = _episodes(tmp_path / "src"), tmp_path / "prep"
    write_npy, calls = flow_stage.write_npy, []

    def failing(path, array):  # the second shard's frames: half written, then the disk is full
        calls.append(path)
        if len(calls) == 3:
            with open(path, "wb") as fh:
                fh.write(np.ascontiguousarray(array).tobytes()[:100])
            raise _full_disk()
        return write_npy(path, array)

    monkeypatch.setattr(flow_stage, "write_npy", failing)
    status, text = _prepare(src, out, workers)
    line = _error_line(text)
    assert status == 2 and line.startswith(f"error: {out / 'work'}/") and f": {NO_SPACE}" in line, line
    assert _temp_files(out) == []
    assert not (out / "manifest.json").exists()
    finished = [s for s in _shards(out) if shard_done(s)]
    assert finished and (workers > 1 or len(finished) == 1)  # the shards finished before stay (in order: one)
    monkeypatch.undo()  # space freed: the next run reuses the finished shards
    status, text = _prepare(src, out, workers)
    assert status == 0, text
    assert json.loads((out / "manifest.json").read_text())["summary"]["reused_shards"] == len(finished)


def test_prepare_runs_out_of_space_writing_the_splits(tmp_path, monkeypatch):
    import cogrobot.data.write_stage as write_stage

    src, out = _episodes(tmp_path / "src"), tmp_path / "prep"
    assert _prepare(src, out)[0] == 0
    manifest = (out / "manifest.json").read_text()
    pwrite = write_stage._pwrite

    def failing(fd, array, offset):
        pwrite(fd, np.ascontiguousarray(array).reshape(-1)[:100], offset)
        raise _full_disk()

    monkeypatch.setattr(write_stage, "_pwrite", failing)
    status, text = _prepare(src, out, 1, "data.min_motion=0.01")  # new settings: the splits are written anew
    line = _error_line(text)
    assert status == 2 and line.startswith(f"error: {out}: {NO_SPACE}"), line
    assert _temp_files(out) == []
    assert (out / "manifest.json").read_text() == manifest  # the dataset prepared before is untouched
    assert all(shard_done(s) for s in _shards(out)) and len(_shards(out)) == 3
