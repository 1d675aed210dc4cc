"""Atomic file writes: write to a temporary file beside the target, fsync, then rename.

A crash or kill mid-write leaves the old file (or nothing), never half a file. A full disk or quota
(ENOSPC, EDQUOT) inside :func:`atomic_path` or :func:`disk_space` becomes a one-line
:class:`~cogrobot.core.errors.DiskFullError` naming the path being written. A finished folder replaces an
older one with :func:`publish_dir` (an atomic exchange where the OS has one: a reader never finds neither);
:func:`staged_dir` is the block that fills a temporary folder and publishes it, or removes it on an error.
:func:`exclusive` holds a lock file, so that two processes do not make the same output at once.
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: Permissions of written files: what a plain open() would give (mkstemp alone makes them 0600).
FILE_MODE = 0o666 & ~_umask()


#: errno values of a write that ran out of room: a full disk, an exhausted quota.
NO_SPACE = frozenset(e for e in (errno.ENOSPC, getattr(errno, "EDQUOT", None)) if e is not None)


def no_space(exc: BaseException, path: str | os.PathLike | None = None):
    """A one-line DiskFullError for ``exc`` if it is an OSError of a full disk or quota, else None.

    It names ``path`` (what was being written), else the error's own file name.
    """
    from cogrobot.core.errors import DiskFullError

    if not isinstance(exc, OSError) or exc.errno not in NO_SPACE:
        return None
    where = path if path is not None else (exc.filename or "(a file)")
    return DiskFullError(
        f"{where}: {os.strerror(exc.errno).lower()}; free some space there or write elsewhere, then run the "
        "command again (what it finished is kept)"
    )


@contextmanager
def disk_space(path: str | os.PathLike) -> Iterator[None]:
    """Raise a full disk or quota inside the block as a one-line DiskFullError naming ``path``.

    For writers that cannot go through :func:`atomic_path` (a shard folder, a staging folder); they remove
    their own temp files.
    """
    try:
        yield
    except OSError as exc:
        err = no_space(exc, path)
        if err is None:
            raise
        raise err from None


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it onto ``path`` if the block succeeds.

    On any error the temporary file is removed; a full disk or quota is raised as DiskFullError naming ``path``.
    """
    path = Path(path)
    with disk_space(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        try:
            yield Path(tmp)
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            os.chmod(tmp, FILE_MODE)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


def write_bytes(path: str | os.PathLike, data: bytes | memoryview) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    write_bytes(path, text.encode())


def write_json(path: str | os.PathLike, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def append_jsonl(path: str | os.PathLike, record: dict, sync: bool = False) -> None:
    """Append ``record`` as one JSON line to ``path`` (made if absent). A last line cut off by a kill is ended
    first, so it stays one bad line (:func:`read_jsonl` counts it) instead of joining this one. ``sync``: fsync
    the line, for a record that must outlive a crash of the machine (a resumable evaluation's episodes)."""
    line = json.dumps(record, default=str) + "\n"
    with open(path, "a+b") as f:
        if f.tell() > 0:
            f.seek(-1, os.SEEK_END)
            if f.read(1) != b"\n":
                line = "\n" + line
        f.write(line.encode())
        if sync:
            f.flush()
            os.fsync(f.fileno())


def read_jsonl(path: str | os.PathLike) -> tuple[list[dict], int]:
    """The JSON objects of a JSON-lines file, one per line, and the count of lines that are not JSON (a line cut
    off by a kill, or being written now); blank lines and other JSON values are skipped."""
    records, bad = [], 0
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            bad += 1
            continue
        if isinstance(rec, dict):
            records.append(rec)
    return records, bad


def read_json(path: str | os.PathLike, missing: str | None = None) -> Any:
    """Parse a JSON file; a one-line DataError naming it when it is absent (``missing`` says why) or corrupt."""
    from cogrobot.core.errors import DataError

    path = Path(path)
    if not path.is_file():
        raise DataError(missing or f"{path}: no such file")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except UnicodeDecodeError:
        raise DataError(f"{path}: not valid JSON (not UTF-8 text)") from None


_AT_FDCWD, _RENAME_EXCHANGE = -100, 2


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False  # not glibc/Linux
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False  # a file system or kernel without the exchange
    raise OSError(err, os.strerror(err), str(a), None, str(b))


@contextmanager
def staged_dir(final: str | os.PathLike) -> Iterator[Path]:
    """A fresh temporary folder beside ``final`` for the block to fill; when the block ends it becomes ``final``
    (:func:`publish_dir`, replacing an older one), and when the block raises it is removed. So ``final`` is
    the old folder (or none) or the whole new one, never a part of it."""
    final = Path(final)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    publish_dir(tmp, final)


def publish_dir(tmp: str | os.PathLike, final: str | os.PathLike) -> Path:
    """Make the finished folder ``tmp`` become ``final`` (same file system), replacing an older ``final``.

    With an existing ``final`` the two are exchanged atomically where the OS can (a reader opening ``final``
    finds the old folder or the new one, never neither), then the old one is removed; elsewhere the old is
    moved aside first, leaving a moment without ``final``.
    """
    tmp, final = Path(tmp), Path(final)
    if not final.exists():
        os.replace(tmp, final)
        return final
    if _exchange(tmp, final):
        shutil.rmtree(tmp, ignore_errors=True)  # tmp now holds the old folder
        return final
    old = final.with_name(f".{final.name}.old-{os.getpid()}")
    shutil.rmtree(old, ignore_errors=True)
    os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)
    return final


@contextmanager
def exclusive(path: str | os.PathLike, waiting=None) -> Iterator[None]:
    """Hold an exclusive advisory lock on the file ``path`` (created if missing) for the block.

    Another process asking for the same lock waits until the block ends; ``waiting()``, if given, is called once
    before such a wait (to say so). The lock goes with the process, so a killed holder never leaves it taken.
    Where the platform has no ``fcntl`` (Windows) the block runs unlocked.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not on the platforms this runs on
        yield
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if waiting is not None:
                waiting()
            fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
