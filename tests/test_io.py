"""Atomic writes: all or nothing, readable like a plain open(), one-line errors for bad JSON."""

import os
import stat
import sys

import pytest

from cogrobot.core.errors import DataError
from cogrobot.io import FILE_MODE, atomic_path, publish_dir, read_json, staged_dir, write_json, write_text


def test_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    target = tmp_path / "a.txt"
    write_text(target, "old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed mid-write")
    assert target.read_text() == "old"
    assert sorted(os.listdir(tmp_path)) == ["a.txt"]


def test_written_files_get_the_usual_permissions(tmp_path):
    write_json(tmp_path / "x.json", {"a": 1})
    assert stat.S_IMODE((tmp_path / "x.json").stat().st_mode) == FILE_MODE
    assert FILE_MODE & stat.S_IRUSR and FILE_MODE & stat.S_IWUSR


def test_read_json_errors_name_the_file(tmp_path):
    with pytest.raises(DataError, match="nothing here"):
        read_json(tmp_path / "missing.json", missing="nothing here")
    bad = tmp_path / "bad.json"
    bad.write_text('{"a": ')
    with pytest.raises(DataError, match=r"bad.json: not valid JSON \(Expecting value at line 1\)"):
        read_json(bad)
    write_json(tmp_path / "ok.json", {"b": [1, 2]})
    assert read_json(tmp_path / "ok.json") == {"b": [1, 2]}


def test_full_disk_in_atomic_path_names_the_target_and_leaves_no_temp(tmp_path):
    import errno

    from cogrobot.core.errors import DiskFullError

    target = tmp_path / "a.bin"
    write_text(target, "old")
    with pytest.raises(DiskFullError, match=rf"^{target}: no space left on device; free some space"):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as write() raises it: no file name
    assert target.read_text() == "old" and sorted(os.listdir(tmp_path)) == ["a.bin"]
    with pytest.raises(PermissionError), atomic_path(target):  # other errors pass through as they are
        raise PermissionError(errno.EACCES, "denied")


def _folder(path, text):
    path.mkdir()
    (path / "weights.txt").write_text(text)
    return path


def test_publish_dir_creates_then_replaces_and_leaves_nothing_beside(tmp_path):
    final = tmp_path / "model"
    publish_dir(_folder(tmp_path / ".new1", "one"), final)
    assert (final / "weights.txt").read_text() == "one"
    publish_dir(_folder(tmp_path / ".new2", "two"), final)
    assert (final / "weights.txt").read_text() == "two"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"], "the old folder and the temp are removed"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="renameat2 is Linux's")
def test_publish_dir_exchanges_in_one_step_on_linux(tmp_path, monkeypatch):
    """The old folder is never moved aside first: the only rename is the exchange."""
    import cogrobot.io as io

    final = _folder(tmp_path / "model", "old")
    renames = []
    monkeypatch.setattr(io.os, "replace", lambda a, b: renames.append((a, b)))
    publish_dir(_folder(tmp_path / ".new", "new"), final)
    assert renames == [] and (final / "weights.txt").read_text() == "new"


def test_publish_dir_without_an_exchange_still_replaces(tmp_path, monkeypatch):
    import cogrobot.io as io

    monkeypatch.setattr(io, "_exchange", lambda a, b: False)  # an OS or file system without renameat2
    final = _folder(tmp_path / "model", "old")
    publish_dir(_folder(tmp_path / ".new", "new"), final)
    assert (final / "weights.txt").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]


def test_staged_dir_publishes_the_whole_folder_or_nothing(tmp_path):
    final = _folder(tmp_path / "model", "old")
    with pytest.raises(RuntimeError, match="killed"), staged_dir(final) as tmp:
        (tmp / "weights.txt").write_text("half")
        raise RuntimeError("killed mid-write")
    assert (final / "weights.txt").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"], "the temporary folder is removed"
    with staged_dir(tmp_path / "new" / "model") as tmp:  # parents made; published when the block ends
        (tmp / "weights.txt").write_text("new")
        assert not (tmp_path / "new" / "model").exists()
    assert (tmp_path / "new" / "model" / "weights.txt").read_text() == "new"
    assert sorted(p.name for p in (tmp_path / "new").iterdir()) == ["model"]


def test_append_jsonl_ends_a_line_cut_off_by_a_kill_first(tmp_path):
    from cogrobot.io import append_jsonl, read_jsonl

    path = tmp_path / "log.jsonl"
    append_jsonl(path, {"step": 1})
    with open(path, "a") as f:
        f.write('{"step": 2, "lo')  # the kill
    append_jsonl(path, {"step": 3}, sync=True)
    assert read_jsonl(path) == ([{"step": 1}, {"step": 3}], 1)
