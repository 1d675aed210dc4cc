"""The Makefile's install step, read with ``make -n`` (nothing runs): what a new user sees before pip starts."""

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
def test_install_says_how_long_it_takes_and_how_much_it_downloads(tmp_path):
    """Issue 16 item 15: the install is silent for minutes while pip downloads; it says so before it starts,
    and pip's output still goes to the log (``make test`` prints nothing more while it runs)."""
    venv = tmp_path / "venv"
    out = subprocess.run(
        ["make", "-n", "-B", f"VENV={venv}", f"{venv}/.stamp-install"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    lines = out.splitlines()
    pip = next(i for i, line in enumerate(lines) if "pip install" in line)
    notice = " ".join(lines[:pip])
    assert "several GB of wheels" in notice and "about 6 minutes" in notice, notice
    assert f"tail -f {venv}/install.log" in notice
    assert f"> {venv}/install.log 2>&1" in out  # pip's own output: in the log, as before


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
def test_a_fresh_install_stops_in_one_line_before_pip_when_the_disk_is_too_full(tmp_path):
    """CI once ran out of disk mid-install (7.7 GB of torch and its CUDA libraries): the install checks the free
    space of the venv's disk first and stops with one line naming what it needs, before pip writes anything."""
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    stub = venv / "bin" / "python"  # a venv without torch whose pip, were it reached, would only fail
    stub.write_text("#!/bin/sh\nexit 1\n")
    stub.chmod(0o755)
    res = subprocess.run(
        ["make", "-B", f"VENV={venv}", "INSTALL_GB=1000000", f"{venv}/.stamp-install"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert res.returncode != 0
    said = [line for line in res.stdout.splitlines() if line.startswith("make: a fresh install")]
    assert len(said) == 1 and "needs about 1000000 GB free" in said[0] and "GB is free" in said[0], res.stdout
    assert not (venv / "install.log").exists() and not (venv / ".stamp-install").exists()
