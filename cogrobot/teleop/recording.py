"""Hand-tracking recordings for teleoperation: JSON lines, read with errors reported by line number.

The format (docs/teleop.md): an optional header line ``{"format": "cogrobot-teleop", "version": 1,
"rate_hz": 60, ...}`` then one line per tracking sample::

    {"t": 0.0167, "left": {"wrist": [[...4 x 4...]], "thumb_tip": [x, y, z], "index_tip": [x, y, z]},
     "right": {...}}

Poses and points are in the tracking device's frame, metres; ``wrist`` is a rigid 4x4 transform.
A hand that is missing or ``null`` was not tracked in that sample.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cogrobot.core.errors import DataError

FORMAT = "cogrobot-teleop"
VERSION = 1
HANDS = ("left", "right")
DEFAULT_RATE_HZ = 60.0
#: Largest allowed deviation of R^T R from I and of det R from 1 before a wrist matrix counts as non-rigid.
RIGID_TOL = 1e-3


@dataclass
class HandSample:
    """One hand at one instant: wrist (4, 4) float64 and the thumb and index fingertips (3,), device frame."""

    wrist: np.ndarray
    thumb_tip: np.ndarray
    index_tip: np.ndarray

    @property
    def pinch(self) -> float:
        """Thumb-tip to index-tip distance, metres."""
        return float(np.linalg.norm(self.thumb_tip - self.index_tip))


@dataclass
class Sample:
    t: float
    hands: dict[str, HandSample | None]


@dataclass
class Recording:
    samples: list[Sample]
    rate_hz: float = DEFAULT_RATE_HZ
    header: dict[str, Any] = field(default_factory=dict)

    @property
    def instruction(self) -> str:
        return str(self.header.get("instruction", ""))

    def __len__(self) -> int:
        return len(self.samples)


def rigid_problem(m: np.ndarray, tol: float = RIGID_TOL) -> str | None:
    """Why (4, 4) ``m`` is not a rigid transform, or None when it is."""
    if m.shape != (4, 4):
        return f"is {'x'.join(map(str, m.shape))}, not 4x4"
    if not np.isfinite(m).all():
        return "has NaN or infinite entries"
    if np.abs(m[3] - [0, 0, 0, 1]).max() > tol:
        return f"is not a rigid transform: last row is {np.round(m[3], 4).tolist()}, not [0, 0, 0, 1]"
    r = m[:3, :3]
    ortho = float(np.abs(r.T @ r - np.eye(3)).max())
    if ortho > tol:
        return f"is not a rigid transform: rotation part is not orthonormal (|R^T R - I| = {ortho:.3g})"
    det = float(np.linalg.det(r))
    if abs(det - 1) > tol:
        return f"is not a rigid transform: det R = {det:.3g} (a reflection)"
    return None


def _vec3(value, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise ValueError(f"{what} must be 3 finite numbers, got {value!r}")
    return arr


def _hand(obj, name: str) -> HandSample | None:
    if obj is None:
        return None
    if not isinstance(obj, dict):
        raise ValueError(f"'{name}' must be an object or null")
    missing = [k for k in ("wrist", "thumb_tip", "index_tip") if k not in obj]
    if missing:
        raise ValueError(f"'{name}' lacks {', '.join(missing)}")
    try:
        wrist = np.asarray(obj["wrist"], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} wrist must be a 4x4 array of numbers") from None
    problem = rigid_problem(wrist)
    if problem:
        raise ValueError(f"{name} wrist {problem}")
    return HandSample(wrist, _vec3(obj["thumb_tip"], f"{name} thumb_tip"), _vec3(obj["index_tip"], f"{name} index_tip"))


def parse_line(text: str) -> Sample | dict:
    """One line -> a :class:`Sample`, or the header dict. Raises ValueError saying what is wrong."""
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"malformed JSON ({exc.msg} at column {exc.colno})") from None
    if not isinstance(obj, dict):
        raise ValueError("each line must be a JSON object")
    if "format" in obj:
        return obj
    if "t" not in obj:
        raise ValueError("sample lacks 't' (seconds)")
    t = obj["t"]
    if isinstance(t, bool) or not isinstance(t, (int, float)):
        raise ValueError(f"'t' must be a number, got {t!r}")
    unknown = sorted(set(obj) - {"t", *HANDS})
    if unknown:
        raise ValueError(f"unknown keys {', '.join(unknown)}; a sample has t, left, right")
    return Sample(float(t), {h: _hand(obj.get(h), h) for h in HANDS})


def time_problem(samples: list[Sample], index: int) -> str | None:
    """Why ``samples[index].t`` is not a valid time (finite, after the previous sample's), or None."""
    t = samples[index].t
    if not math.isfinite(t):
        return f"sample {index}: 't' must be a finite number of seconds, got {t}"
    if index and t <= samples[index - 1].t:
        return f"sample {index}: 't' = {t} does not increase (previous sample at {samples[index - 1].t})"
    return None


def read_recording(path: str | os.PathLike) -> Recording:
    """Read and validate a JSON-lines recording; errors are :class:`DataError` ``PATH:LINE: problem``."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"teleop recording {path} does not exist")
    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise DataError(f"{path}:{line}: not UTF-8 text (byte 0x{data[exc.start]:02x}); a recording is UTF-8") from None
    header: dict[str, Any] = {}
    samples: list[Sample] = []
    # lines end at \n, \r\n or \r as in text mode (str.splitlines would also split at U+2028 inside strings)
    for lineno, line in enumerate(text.replace("\r\n", "\n").replace("\r", "\n").split("\n"), start=1):
        if not line.strip():
            continue
        try:
            item = parse_line(line)
            if isinstance(item, dict):
                if samples or header:
                    raise ValueError("the header must be the first line")
                _check_header(item)
                header = item
                continue
            samples.append(item)
            problem = time_problem(samples, len(samples) - 1)
            if problem:
                raise ValueError(problem)
        except ValueError as exc:
            raise DataError(f"{path}:{lineno}: {exc}") from None
    if not samples:
        raise DataError(f"{path}: no samples")
    return Recording(samples, float(header.get("rate_hz", DEFAULT_RATE_HZ)), header)


def _check_header(obj: dict) -> None:
    if obj.get("format") != FORMAT:
        raise ValueError(f"header format must be '{FORMAT}', got {obj.get('format')!r}")
    if obj.get("version", VERSION) != VERSION:
        raise ValueError(f"unsupported version {obj.get('version')!r}; this reader knows version {VERSION}")
    rate = obj.get("rate_hz", DEFAULT_RATE_HZ)
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0 < rate < math.inf:
        raise ValueError(f"rate_hz must be a positive number, got {rate!r}")


def write_recording(path: str | os.PathLike, recording: Recording) -> None:
    """Write ``recording`` as JSON lines (atomically), header first."""
    from cogrobot.io import write_text

    header = {"format": FORMAT, "version": VERSION, **recording.header, "rate_hz": recording.rate_hz}
    lines = [json.dumps(header)]
    for i, s in enumerate(recording.samples):
        problem = time_problem(recording.samples, i)
        if problem:
            raise DataError(f"{path}: {problem}")
        obj: dict[str, Any] = {"t": s.t}
        for h in HANDS:
            hand = s.hands.get(h)
            obj[h] = (
                None
                if hand is None
                else {
                    "wrist": np.asarray(hand.wrist, dtype=np.float64).round(9).tolist(),
                    "thumb_tip": np.asarray(hand.thumb_tip, dtype=np.float64).round(9).tolist(),
                    "index_tip": np.asarray(hand.index_tip, dtype=np.float64).round(9).tolist(),
                }
            )
        lines.append(json.dumps(obj))
    write_text(path, "\n".join(lines) + "\n")
