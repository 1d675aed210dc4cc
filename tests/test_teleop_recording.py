"""Teleop recordings: round trip, and every kind of bad line reported with its line number."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cogrobot.core.errors import DataError
from cogrobot.teleop.recording import HandSample, Recording, Sample, read_recording, rigid_problem, write_recording

EYE = np.eye(4).tolist()


def hand(wrist=EYE, thumb=(0.0, 0.0, 0.0), index=(0.05, 0.0, 0.0)):
    return {"wrist": wrist, "thumb_tip": list(thumb), "index_tip": list(index)}


def write_lines(path, lines):
    path.write_text("\n".join(x if isinstance(x, str) else json.dumps(x) for x in lines) + "\n")
    return path


HEADER = {"format": "cogrobot-teleop", "version": 1, "rate_hz": 60, "instruction": "lift the bag"}


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    wrist = np.eye(4)
    wrist[:3, :3] = q * np.sign(np.linalg.det(q))
    wrist[:3, 3] = [0.1, 0.2, 0.3]
    rec = Recording(
        [Sample(0.0, {"left": HandSample(wrist, np.zeros(3), np.array([0.03, 0, 0])), "right": None})],
        rate_hz=30.0,
        header={"instruction": "lift the bag"},
    )
    write_recording(tmp_path / "r.jsonl", rec)
    back = read_recording(tmp_path / "r.jsonl")
    assert back.rate_hz == 30.0 and back.instruction == "lift the bag" and len(back) == 1
    np.testing.assert_allclose(back.samples[0].hands["left"].wrist, wrist, atol=1e-8)
    assert back.samples[0].hands["right"] is None
    assert back.samples[0].hands["left"].pinch == pytest.approx(0.03)


def test_header_is_optional_and_rate_defaults_to_60(tmp_path):
    rec = read_recording(
        write_lines(tmp_path / "r.jsonl", [{"t": 0.0, "left": hand()}, "", {"t": 0.1, "right": hand()}])
    )
    assert rec.rate_hz == 60.0 and len(rec) == 2 and rec.samples[0].hands["right"] is None


SCALED = (np.diag([1.1, 1.0, 1.0, 1.0])).tolist()
REFLECTED = (np.diag([1.0, 1.0, -1.0, 1.0])).tolist()
BAD_ROW = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.5, 1]]


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ('{"t": 0.2, "left": ', "malformed JSON"),
        (
            {"t": 0.2, "left": hand(wrist=SCALED)},
            "left wrist is not a rigid transform: rotation part is not orthonormal",
        ),
        ({"t": 0.2, "right": hand(wrist=REFLECTED)}, r"right wrist is not a rigid transform: det R = -1"),
        (
            {"t": 0.2, "left": hand(wrist=BAD_ROW)},
            r"left wrist is not a rigid transform: last row is \[0.0, 0.0, 0.5, 1.0\], not \[0, 0, 0, 1\]",
        ),
        ({"t": 0.2, "left": hand(wrist=[[1, 0, 0], [0, 1, 0], [0, 0, 1]])}, "left wrist is 3x3, not 4x4"),
        ({"t": 0.2, "left": hand(wrist=np.full((4, 4), np.nan).tolist())}, "left wrist has NaN or infinite entries"),
        ({"t": 0.2, "left": {"wrist": EYE}}, "'left' lacks thumb_tip, index_tip"),
        ({"t": 0.2, "left": hand(thumb=(0.0, 0.0))}, "left thumb_tip must be 3 finite numbers"),
        ({"t": 0.05, "left": hand()}, r"sample 2: 't' = 0.05 does not increase \(previous sample at 0.1\)"),
        ({"left": hand()}, "sample lacks 't'"),
        ({"t": 0.2, "head": hand()}, "unknown keys head"),
        ("[1, 2]", "each line must be a JSON object"),
        (HEADER, "the header must be the first line"),
    ],
)
def test_bad_line_reported_with_its_number(tmp_path, bad, message):
    lines = [HEADER, {"t": 0.0, "left": hand()}, {"t": 0.1, "left": hand(), "right": None}, bad]
    path = write_lines(tmp_path / "rec.jsonl", lines)
    with pytest.raises(DataError, match=rf"rec\.jsonl:4: {message}"):
        read_recording(path)


def test_bad_header_and_empty_files(tmp_path):
    with pytest.raises(DataError, match=r":1: header format must be 'cogrobot-teleop'"):
        read_recording(write_lines(tmp_path / "a.jsonl", [{"format": "other"}]))
    with pytest.raises(DataError, match=r":1: rate_hz must be a positive number"):
        read_recording(write_lines(tmp_path / "b.jsonl", [{**HEADER, "rate_hz": 0}]))
    for rate in ("NaN", "Infinity"):
        with pytest.raises(DataError, match=r":1: rate_hz must be a positive number"):
            read_recording(write_lines(tmp_path / "b.jsonl", [json.dumps(HEADER).replace("60", rate)]))
    with pytest.raises(DataError, match="no samples"):
        read_recording(write_lines(tmp_path / "c.jsonl", [HEADER]))
    with pytest.raises(DataError, match="does not exist"):
        read_recording(tmp_path / "missing.jsonl")


def test_rigid_problem_accepts_rotations_within_tolerance():
    m = np.eye(4)
    m[:3, :3] += 1e-5  # float noise from a tracker
    assert rigid_problem(m) is None
    m[:3, :3] *= 1.01
    assert "not orthonormal" in rigid_problem(m)


@pytest.mark.parametrize("bad", ["NaN", "Infinity", "-Infinity"])
@pytest.mark.parametrize("index", [0, 2])
def test_non_finite_time_refused_naming_file_sample_and_field(tmp_path, bad, index):
    # json.loads reads NaN/Infinity; a non-finite t also slips past the "time increases" check (NaN compares false)
    lines = [json.dumps({"t": 0.1 * i, "left": hand()}) for i in range(3)]
    lines[index] = lines[index].replace(f'"t": {0.1 * index}', f'"t": {bad}')
    path = write_lines(tmp_path / "rec.jsonl", [HEADER, *lines])
    with pytest.raises(DataError, match=rf"rec\.jsonl:{index + 2}: sample {index}: 't' must be a finite number"):
        read_recording(path)


def test_writer_refuses_non_finite_or_non_increasing_time(tmp_path):
    h = HandSample(np.eye(4), np.zeros(3), np.array([0.03, 0, 0]))
    for times, message in (
        ([0.0, float("nan")], "sample 1: 't' must be a finite number"),
        ([0.0, 0.0], "sample 1: 't'"),
    ):
        rec = Recording([Sample(t, {"left": h, "right": None}) for t in times])
        with pytest.raises(DataError, match=rf"out\.jsonl: {message}"):
            write_recording(tmp_path / "out.jsonl", rec)
        assert not list(tmp_path.iterdir())  # nothing written, no temp file left


def test_non_utf8_file_is_a_one_line_error(tmp_path):
    path = tmp_path / "rec.jsonl"
    path.write_bytes(json.dumps(HEADER).encode() + b'\n{"t": 0.0, "left": null, "note": "caf\xe9"}\n')
    with pytest.raises(DataError, match=r"rec\.jsonl:2: not UTF-8 text"):
        read_recording(path)
