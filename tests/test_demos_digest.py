"""scripts/demos_digest.py: a re-recorded demonstration set is checked bitwise against a committed digest."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "demos_digest.py"


def _episode(path: Path, seed: int, action_shift: float = 0.0) -> None:
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        f.attrs["task"], f.attrs["seed"] = "lift", seed
        f["action"] = rng.standard_normal((5, 4)).astype(np.float32) + action_shift
        f["observations/images/front"] = rng.integers(0, 255, (5, 8, 8, 3), dtype=np.uint8)
        f["geometry/body_names"] = np.array(["a", "b"], dtype=object)


def _digest(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True)


def test_the_same_episodes_pass_and_a_changed_one_is_named(tmp_path):
    demos = tmp_path / "demos"
    demos.mkdir()
    for i in range(3):
        _episode(demos / f"episode_{i:04d}.hdf5", i)
    digest = tmp_path / "demos.sha256"
    assert _digest(demos, "--out", digest).returncode == 0
    assert len(digest.read_text().splitlines()) == 3

    again = tmp_path / "again"  # the same content written again: new files, the same digest
    again.mkdir()
    for i in range(3):
        _episode(again / f"episode_{i:04d}.hdf5", i)
    ok = _digest(again, "--check", digest)
    assert ok.returncode == 0 and "the 3 episodes" in ok.stdout

    _episode(again / "episode_0001.hdf5", 1, action_shift=1e-6)
    bad = _digest(again, "--check", digest)
    assert bad.returncode == 1 and "episode_0001.hdf5 differs" in bad.stderr

    (again / "episode_0001.hdf5").unlink()
    short = _digest(again, "--check", digest)
    assert short.returncode == 1


def test_an_empty_folder_or_a_missing_digest_is_a_one_line_error(tmp_path):
    out = _digest(tmp_path)
    assert out.returncode == 2 and "no episode_" in out.stderr
    _episode(tmp_path / "episode_0000.hdf5", 0)
    missing = _digest(tmp_path, "--check", tmp_path / "none.sha256")
    assert (
        missing.returncode == 2
        and missing.stderr.strip() == f"--check {tmp_path / 'none.sha256'}: no such digest file (write one with --out)"
    )
