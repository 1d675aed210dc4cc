"""Atomic writes: all or nothing, readable like a plain open(), one-line errors for bad JSON."""

import os
import stat

import pytest

from cogrobot.core.errors import DataError
from cogrobot.io import FILE_MODE, atomic_path, read_json, write_json, write_text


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
