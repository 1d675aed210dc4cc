"""``cogrobot sim``: demos write only successes that the data pipeline reads; render/animate write pictures."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import imageio.v3 as iio
import numpy as np
import pytest
from click.testing import CliRunner

from cogrobot.cli import main
from cogrobot.data.episodes import list_episodes, read_episode
from cogrobot.plugins.sim_aloha import AlohaSim
from cogrobot.sim.demos import generate_demos


def test_demos_cli_writes_successful_episodes_with_summary(tmp_path):
    out = tmp_path / "demos"
    res = CliRunner().invoke(
        main,
        [
            "sim",
            "demos",
            "--sim",
            "aloha",
            "--task",
            "transfer-cube",
            "--episodes",
            "1",
            "--first-seed",
            "4",
            "--out",
            str(out),
            "--image-size",
            "32",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "1 successes in 1 attempts" in res.output and "s/episode" in res.output
    files = list_episodes(out)
    assert [f.name for f in files] == ["episode_0000.hdf5"]
    ep = read_episode(files[0])
    assert ep.instruction.startswith("pick up the red cube") and ep.embodiment == "aloha"
    assert ep.camera("front").shape[1:] == (32, 32, 3) and ep.attrs["seed"] == 4 and ep.attrs["task"] == "transfer-cube"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["attempts"] == 1 and summary["successes"] == 1 and summary["failures"] == {}


class _Flaky(AlohaSim):
    """Every odd seed goes unstable at the first step."""

    name = "aloha-flaky-test"

    def step(self, action):
        if self._steps == 0 and self._seed % 2:
            self.data.qacc[:] = np.nan
            self.data.qvel[:] = np.nan
        return super().step(action)

    def reset(self, seed):
        self._seed = seed
        return super().reset(seed)


def test_unstable_attempts_are_counted_not_written(tmp_path):
    sim = _Flaky({"image_size": 16})
    try:
        summary = generate_demos(sim, 1, tmp_path, first_seed=1, progress=False)
    finally:
        sim.close()
    assert summary["successes"] == 1 and summary["attempts"] == 2
    assert list(summary["failures"]) == ["simulation unstable at step 1"]
    assert len(list_episodes(tmp_path)) == 1 and read_episode(tmp_path / "episode_0000.hdf5").attrs["seed"] == 2


def test_a_second_call_resumes_after_the_attempts_already_made(tmp_path):
    sim = _Flaky({"image_size": 16})
    try:
        generate_demos(sim, 1, tmp_path, first_seed=1, progress=False)  # seed 1 fails, seed 2 is episode 0
        first = (tmp_path / "episode_0000.hdf5").stat().st_mtime_ns
        summary = generate_demos(sim, 2, tmp_path, first_seed=1, progress=False)
        other = generate_demos(sim, 1, tmp_path / "other", first_seed=3, progress=False)
    finally:
        sim.close()
    # seeds 1 and 3 fail, 2 and 4 succeed: the second call went on from seed 3
    assert summary["attempts"] == 4 and summary["successes"] == 2
    assert summary["failures"] == {"simulation unstable at step 1": 2}
    assert (tmp_path / "episode_0000.hdf5").stat().st_mtime_ns == first  # not made again
    assert read_episode(tmp_path / "episode_0001.hdf5").attrs["seed"] == 4
    assert other["attempts"] == 2  # other settings (another first seed) start over


def test_render_and_animate_write_pictures(tmp_path):
    png, gif = tmp_path / "scene.png", tmp_path / "demo.gif"
    r = CliRunner().invoke(
        main,
        [
            "sim",
            "render",
            "--sim",
            "aloha",
            "--task",
            "insertion",
            "--out",
            str(png),
            "--image-size",
            "64",
            "--seed",
            "3",
        ],
    )
    assert r.exit_code == 0, r.output
    img = iio.imread(png)
    assert img.shape == (64, 64, 3) and img.std() > 10
    r = CliRunner().invoke(
        main, ["sim", "animate", "--sim", "aloha", "--out", str(gif), "--image-size", "32", "--every", "10"]
    )
    assert r.exit_code == 0 and "success" in r.output, r.output
    frames = iio.imread(gif, index=None)
    assert frames.shape[0] > 20 and frames.shape[1:3] == (32, 32)
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 0.5  # the scene changes


def test_unknown_task_is_one_line_listing_the_valid_ones(tmp_path):
    r = CliRunner().invoke(
        main, ["sim", "render", "--sim", "aloha", "--task", "fold", "--out", str(tmp_path / "x.png")]
    )
    assert r.exit_code == 2
    assert "valid tasks: insertion, transfer-cube" in r.output and len(r.output.strip().splitlines()) == 1


@pytest.mark.parametrize("sim", ["aloha", "robosuite"])
def test_a_command_that_renders_exits_without_gl_tracebacks(tmp_path, sim):
    """Issue 16 item 6: MuJoCo's EGL renderers were freed after their context at exit ("Exception ignored")."""
    import subprocess
    import sys

    cmd = [sys.executable, "-c", "from cogrobot.cli import main; main()", "sim", "render", "--sim", sim]
    cmd += ["--image-size", "32", "--out", str(tmp_path / "r.png")]
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert (tmp_path / "r.png").is_file()
    for sign in ("Traceback", "Exception ignored"):
        assert sign not in res.stderr and sign not in res.stdout, res.stderr[-2000:]
