"""The goal cache (``cogrobot policy goals``) and the goals training takes from it.

A stand-in planner writes the plan's step into channel 0 and the frame index into channel 1 of every
predicted frame (its flow video: step and 100 + index), so a training goal says where it came from.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from cogrobot.control.goal_cache import plan_episodes, plan_seed
from cogrobot.control.planner import Plan, Planner
from cogrobot.core import ConfigError, DataError, Episode
from cogrobot.data.episodes import write_episode
from cogrobot.policy.data import GoalSource, PolicyDataset
from cogrobot.policy.goals import GoalCache, pick

F, INTERVAL, EVERY = 5, 3, 4  # frames per plan, steps between its frames, steps between plans


class CodePlanner(Planner):
    """Frame j of the plan made at step p is (p, 10 j, 7); its flow-video frame (p, 100 + j, 9); 8 x 8 px."""

    predicts_flow = True

    def __init__(self, fail_after: int | None = None, flow: bool = True):
        self.calls, self.seeds, self.fail_after, self.flow = 0, [], fail_after, flow

    def reset(self, seed, sim):
        self.seeds.append(seed)

    def plan(self, frame, instruction, step):
        if self.fail_after is not None and self.calls >= self.fail_after:
            raise KeyboardInterrupt("killed")  # what a Ctrl-C or a kill in the middle of an episode leaves
        self.calls += 1
        j = np.arange(F)
        frames = np.zeros((F, 8, 8, 3), np.uint8)
        frames[..., 0], frames[..., 1], frames[..., 2] = step, (10 * j)[:, None, None], 7
        flow = np.zeros_like(frames)
        flow[..., 0], flow[..., 1], flow[..., 2] = step, (100 + j)[:, None, None], 9
        return Plan(frames, flow if self.flow else None)


RECORD = {"models": {"stand-in": "0"}, "frame_interval": INTERVAL, "frames": F, "size": [8, 8], "flow": True}


def episode(steps: int, seed: int = 0) -> Episode:
    """Frame t is filled with 5 t."""
    frames = np.broadcast_to((np.arange(steps, dtype=np.uint8) * 5)[:, None, None, None], (steps, 8, 8, 3)).copy()
    rng = np.random.default_rng(seed)
    return Episode(
        images={"top": frames},
        qpos=rng.normal(size=(steps, 4)).astype(np.float32),
        action=rng.normal(size=(steps, 3)).astype(np.float32),
        instruction="lift",
    )


def write_episodes(folder, lengths=(13, 10)):
    for i, n in enumerate(lengths):
        write_episode(folder / f"ep{i}.hdf5", episode(n, i))
    return folder


def build(eps, out, planner=None, **kw):
    args = dict(every=EVERY, progress=False, log=lambda msg: None)
    return plan_episodes(planner or CodePlanner(), RECORD, eps, out, **{**args, **kw})


@pytest.fixture()
def cache(tmp_path):
    eps = write_episodes(tmp_path / "eps")
    build(eps, tmp_path / "cache")
    return eps, tmp_path / "cache"


def decode(img, channels: int = 2) -> tuple[int, ...]:
    """A goal tensor (3, S, S) in [0, 1] -> its first ``channels`` channels as bytes."""
    v = np.rint(img.mean(dim=(-2, -1)).numpy() * 255).astype(int)
    return tuple(int(x) for x in v[:channels])


def test_pick_latest_plan_and_closest_frame():
    steps = np.array([0, 4, 8, 12])
    assert pick(steps, 0, 1, 3, 5) == (0, 0)  # 1 step ahead: frame 0 (step 0) is closer than frame 1 (step 3)
    assert pick(steps, 5, 6, 3, 5) == (1, 1)  # the plan made at 4; frame 1 shows step 7, frame 0 step 4
    assert pick(steps, 4, 5, 2, 5) == (1, 1)  # half way between frames 0 and 1: the later one
    assert pick(steps, 7, 40, 3, 5) == (1, 4)  # beyond the plan: its last frame
    assert pick(steps, 12, 14, 3, 5, fixed=-1) == (3, 4) and pick(steps, 3, 4, 3, 5, fixed=2) == (0, 2)
    with pytest.raises(DataError, match="outside the cache's 5-frame plans"):
        pick(steps, 3, 4, 3, 5, fixed=5)


def test_bad_episode_files_are_skipped_and_listed_or_stop_with_strict(tmp_path):
    """As every command that reads episodes: a truncated file is skipped and listed, --strict stops."""
    import os

    eps = write_episodes(tmp_path / "eps", lengths=(13, 10, 9))
    os.truncate(eps / "ep1.hdf5", (eps / "ep1.hdf5").stat().st_size // 2)
    logs = []
    summary = build(eps, tmp_path / "cache", log=logs.append)
    assert summary["bad_episodes"] == 1 and summary["bad"][0]["episode"] == "ep1"
    assert any(m.startswith("[goals] skipped ep1:") for m in logs)
    manifest = json.loads((tmp_path / "cache" / "goals.json").read_text())
    assert manifest["complete"] and sorted(manifest["episodes"]) == ["ep0", "ep2"]
    with pytest.raises(DataError, match="ep1.hdf5"):
        build(eps, tmp_path / "strict", strict=True)
    for i in (0, 2):
        os.truncate(eps / f"ep{i}.hdf5", 10)
    with pytest.raises(DataError, match="no usable episode"):
        build(eps, tmp_path / "none")


def test_cache_layout_and_seeds(cache, tmp_path):
    eps, out = cache
    manifest = json.loads((out / "goals.json").read_text())
    assert manifest["complete"] and manifest["every"] == EVERY and manifest["key"]
    assert set(manifest["episodes"]) == {"ep0", "ep1"} and manifest["episodes"]["ep0"]["plans"] == 4
    c = GoalCache(out)
    assert (c.every, c.frame_interval, c.frames, c.has_flow) == (EVERY, INTERVAL, F, True)
    plans = c.episode("ep0", flow=True)
    assert plans.steps.tolist() == [0, 4, 8, 12] and plans.frames.shape == (4, F, 8, 8, 3)
    assert plans.frames.dtype == np.uint8 and plans.flow.shape == plans.frames.shape
    assert plans.frames[2, 3, 0, 0].tolist() == [8, 30, 7] and plans.flow[2, 3, 0, 0].tolist() == [8, 103, 9]
    assert c.episode("ep0").flow is None  # the flow videos are read only when asked for
    planner = CodePlanner()
    build(eps, tmp_path / "again", planner)
    assert planner.seeds[:2] == [plan_seed(0, "ep0", 0), plan_seed(0, "ep0", 4)]  # a seed per (episode, step)


def test_a_killed_build_continues_where_it_stopped(tmp_path):
    eps = write_episodes(tmp_path / "eps", (13, 10, 9))
    out = tmp_path / "cache"
    with pytest.raises(KeyboardInterrupt):
        build(eps, out, CodePlanner(fail_after=5))  # ep0 has 4 plans: killed during ep1's second
    manifest = json.loads((out / "goals.json").read_text())
    assert list(manifest["episodes"]) == ["ep0"] and not manifest["complete"]
    assert not (out / "episodes" / "ep1.npz").exists()
    with pytest.raises(DataError, match="no plans for episode"):
        GoalCache(out).check(["ep0", "ep1"], [eps / "ep0.hdf5", eps / "ep1.hdf5"])
    with pytest.raises(DataError, match="unfinished"):
        GoalCache(out).check(["ep0"], [eps / "ep0.hdf5"])
    planner = CodePlanner()
    summary = build(eps, out, planner)
    assert summary["reused"] == 1 and summary["planned_now"] == 2 and planner.calls == 3 + 3
    whole = tmp_path / "whole"
    assert build(eps, whole)["key"] == summary["key"]
    for name in ("ep0", "ep1", "ep2"):
        a, b = GoalCache(out).episode(name, flow=True), GoalCache(whole).episode(name, flow=True)
        assert np.array_equal(a.frames, b.frames) and np.array_equal(a.flow, b.flow)
    again = CodePlanner()
    assert build(eps, out, again)["planned_now"] == 0 and again.calls == 0  # complete: nothing to do


def test_every_plan_of_a_cache_runs_under_one_compile_mode_from_all_of_its_plans(tmp_path, monkeypatch):
    from cogrobot import runtime

    class ModePlanner(CodePlanner):
        def plan(self, frame, instruction, step):
            plan = super().plan(frame, instruction, step)
            self.modes.append(runtime.compile_mode())
            return plan

    monkeypatch.delenv(runtime.COMPILE_ENV, raising=False)
    monkeypatch.setattr(runtime, "COMPILE_AFTER_PLANS", 10)  # the cache below makes 4 + 3 + 3 plans
    eps = write_episodes(tmp_path / "eps", (13, 10, 9))
    first = ModePlanner(fail_after=5)
    first.modes = []
    with pytest.raises(KeyboardInterrupt):
        build(eps, tmp_path / "cache", first)
    rest = ModePlanner()
    rest.modes = []
    summary = build(eps, tmp_path / "cache", rest)
    assert first.modes == ["on"] * 5 and rest.modes == ["on"] * 6, "the resumed run's 6 plans too: all 10 count"
    assert summary["compile"] == "on" and runtime.compile_mode() == "auto", "put back afterwards"
    monkeypatch.setattr(runtime, "COMPILE_AFTER_PLANS", 11)
    assert build(eps, tmp_path / "other")["compile"] == "off"
    # a cache resumed under another explicit mode keeps the one it was begun with, and says so
    monkeypatch.setenv(runtime.COMPILE_ENV, "on")
    first, logs = ModePlanner(fail_after=5), []
    first.modes = []
    with pytest.raises(KeyboardInterrupt):
        build(eps, tmp_path / "third", first)
    monkeypatch.setenv(runtime.COMPILE_ENV, "off")
    rest = ModePlanner()
    rest.modes = []
    assert build(eps, tmp_path / "third", rest, log=logs.append)["compile"] == "on" and rest.modes == ["on"] * 6
    assert any("was begun with compile on: its remaining plans use it too, not off" in m for m in logs)


KILLER = """
import os, signal, sys
import numpy as np
from cogrobot.control.goal_cache import plan_episodes
from cogrobot.control.planner import Plan

class Planner:
    calls = 0
    def reset(self, seed, sim):
        pass
    def plan(self, frame, instruction, step):
        Planner.calls += 1
        if Planner.calls == int(sys.argv[3]):
            os.kill(os.getpid(), signal.SIGKILL)
        return Plan(np.full((5, 8, 8, 3), step, np.uint8), None)

record = {"models": {"stand-in": "0"}, "frame_interval": 3, "frames": 5, "size": [8, 8], "flow": False}
plan_episodes(Planner(), record, sys.argv[1], sys.argv[2], every=4, progress=False)
"""


@pytest.mark.slow  # two processes that import torch: about 15 s here; the in-process test above is the fast one
def test_a_process_killed_mid_episode_leaves_a_cache_that_a_rerun_completes(tmp_path):
    import subprocess
    import sys

    eps = write_episodes(tmp_path / "eps", (13, 10, 9))
    out = tmp_path / "cache"
    run = [sys.executable, "-c", KILLER, str(eps), str(out)]
    killed = subprocess.run([*run, "7"], capture_output=True, text=True)  # SIGKILL in ep1's third plan
    assert killed.returncode == -9, killed.stderr
    assert list(json.loads((out / "goals.json").read_text())["episodes"]) == ["ep0"]
    assert not (out / "episodes" / "ep1.npz").exists()
    done = subprocess.run([*run, "0"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    c = GoalCache(out)
    steps = [c.episode(n).steps.tolist() for n in ("ep0", "ep1", "ep2")]
    assert c.complete and steps == [[0, 4, 8, 12], [0, 4, 8], [0, 4, 8]]


def test_other_settings_are_refused_and_changed_episodes_replanned(cache):
    eps, out = cache
    with pytest.raises(ConfigError, match="another planner or other settings.*--force"):
        build(eps, out, every=8)
    assert build(eps, out, every=8, force=True)["planned_now"] == 2
    write_episode(eps / "ep1.hdf5", episode(11, seed=5))
    summary = build(eps, out, every=8)
    assert summary["planned_now"] == 1 and summary["reused"] == 1
    write_episode(eps / "ep1.hdf5", episode(11, seed=6))
    with pytest.raises(DataError, match="differs from the file the cache was made from"):
        PolicyDataset.from_files([eps / "ep1.hdf5"], image_size=16, goals=GoalSource("planner", GoalCache(out)))
    source = GoalSource("planner", GoalCache(out))
    PolicyDataset.from_files([eps / "ep0.hdf5"], camera="top", image_size=16, goals=source)  # 'top' is the first
    with pytest.raises(DataError, match="planned from camera 'top', the policy trains on 'side'"):
        PolicyDataset.from_files([eps / "ep0.hdf5"], camera="side", image_size=16, goals=source)


def dataset(eps, out, **goals) -> PolicyDataset:
    source = GoalSource(**{"kind": "planner", "cache": GoalCache(out), **goals})
    paths = [eps / "ep0.hdf5", eps / "ep1.hdf5"]
    return PolicyDataset.from_files(paths, image_size=16, horizon=4, goal_horizon=6, seed=1, goals=source)


def test_training_goals_come_from_the_latest_plan_closest_to_t_plus_n(cache):
    eps, out = cache
    ds = dataset(*cache)
    assert ds.names == ["ep0", "ep1"]
    for epoch in range(2):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            ep, t = ds.locate(i)
            target = min(t + ds.goal_offset(i), len(ds.actions[ep]) - 1)
            p = EVERY * (t // EVERY)
            j = min(max(int(np.floor((target - p) / INTERVAL + 0.5)), 0), F - 1)
            sample = ds[i]
            assert decode(sample["goal"]) == (p, 10 * j), (ep, t, target)
            assert int(sample["goal_step"]) == p + j * INTERVAL
            assert "goal_flow" not in sample


def test_fixed_frame_mixed_real_goals_and_flow_frames(cache):
    fixed = dataset(*cache, fixed_frame=-1)
    for i in range(len(fixed)):
        _, t = fixed.locate(i)
        assert decode(fixed[i]["goal"]) == (EVERY * (t // EVERY), 10 * (F - 1))
    mixed = dataset(*cache, real_fraction=0.5, flow=True)
    real = 0
    for epoch in range(4):
        mixed.set_epoch(epoch)
        for i in range(len(mixed)):
            ep, t = mixed.locate(i)
            s = mixed[i]
            flow_step, flow_j = decode(s["goal_flow"])
            assert flow_step == EVERY * (t // EVERY) and 100 <= flow_j < 100 + F  # the same plan
            g = decode(s["goal"], 3)
            if g[2] != 7:  # a real frame: every channel shows 5 * step
                real += 1
                step = min(t + mixed.goal_offset(i), len(mixed.actions[ep]) - 1)
                assert int(s["goal_step"]) == step and g == (5 * step,) * 3
            else:
                assert g[:2] == (flow_step, 10 * (flow_j - 100))  # the goal and its flow frame share their index
    assert 0.35 < real / (4 * len(mixed)) < 0.65
    eps, out = cache
    plan_episodes(
        CodePlanner(flow=False), {**RECORD, "flow": False}, eps, out.parent / "rgb", every=EVERY, progress=False
    )
    assert GoalCache(out.parent / "rgb").episode("ep0", flow=True).flow is None
    with pytest.raises(DataError, match="holds no flow videos"):
        dataset(eps, out.parent / "rgb", flow=True)


def test_cli_errors_are_one_line(tmp_path, tiny):
    """What a user meets first: help, a planner folder without models, a missing cache, a cache without flow."""
    from click.testing import CliRunner

    from cogrobot.cli import main

    def run(*args):
        result = CliRunner().invoke(main, list(args))
        lines = [line for line in result.output.splitlines() if line.strip()]
        return result.exit_code, lines[-1] if lines else "", len(lines)

    code, _, _ = run("policy", "goals", "--help")
    assert code == 0
    help_text = CliRunner().invoke(main, ["policy", "goals", "--help"]).output
    assert "--planner" in help_text and "--every" in help_text and "goal_cache" in help_text
    eps = write_episodes(tmp_path / "eps")
    (tmp_path / "empty").mkdir()
    goals = ["policy", "goals", "--episodes", str(eps), "--out", str(tmp_path / "c")]
    assert run(*goals, "--planner", str(tmp_path / "empty")) == (
        2,
        f"error: {tmp_path / 'empty'}: no trained models (no train/ folder); run 'cogrobot train ...' first",
        1,
    )
    code, line, _ = run(*goals, "--planner", str(tmp_path / "nowhere"))
    assert code == 2 and "does not exist" in line

    train = ["train", "policy", "--episodes", str(eps), "--run-dir", str(tmp_path / "run")]
    train += tiny.args(policy="goal-diffusion")
    code, line, n = run(*train, "--set", "policy.goal_source=planner")
    assert (code, n) == (2, 1) and "goal_source 'planner' needs goal_cache" in line
    code, line, n = run(*train, "--set", "policy.goal_source=planner", "--set", f"policy.goal_cache={tmp_path / 'c'}")
    assert (code, n) == (2, 1) and "no goal cache here (make one with 'cogrobot policy goals')" in line
    plan_episodes(CodePlanner(flow=False), {**RECORD, "flow": False}, eps, tmp_path / "c", every=4, progress=False)
    code, line, n = run(*train, "--set", "policy.goal_flow=channels", "--set", f"policy.goal_cache={tmp_path / 'c'}")
    assert (code, n) == (2, 1) and "holds no flow videos" in line


@pytest.mark.slow  # about 22 s on a busy 2-core machine: three tiny trainings, the plans and a policy training
def test_cli_caches_a_tiny_video_runs_plans_and_a_policy_trains_on_them(tmp_path, tiny, tiny_data):
    """``cogrobot policy goals`` with a real (tiny, 2-step) text-to-flow + flow-to-video run, then
    ``cogrobot train policy`` on its goals and flow frames."""
    from click.testing import CliRunner

    from cogrobot.cli import main

    run, eps = tmp_path / "video", tiny_data.parent / "eps"
    for task in ("autoencoder", "text-to-flow", "flow-to-video"):
        tiny.train(task, tiny.video_config(), run, tiny_data)
    args = ["policy", "goals", "--planner", str(run), "--episodes", str(eps), "--out", str(tmp_path / "goals")]
    result = CliRunner().invoke(main, [*args, "--every", "16", "--sample-steps", "1"])
    assert result.exit_code == 0, result.output
    c = GoalCache(tmp_path / "goals")
    frames, size = tiny.data_section()["num_frames"], tiny.data_section()["size"]
    assert c.complete and c.every == 16 and c.frames == frames and c.has_flow and c.frame_interval == 2
    plans = c.episode("ep0", flow=True)
    assert plans.steps.tolist() == [0, 16] and plans.frames.shape == (2, frames, size, size, 3)
    assert plans.flow.shape == plans.frames.shape and plans.frames.std() > 0
    again = CliRunner().invoke(main, [*args, "--every", "16", "--sample-steps", "1"])
    assert again.exit_code == 0 and '"planned_now": 0' in again.output
    other = CliRunner().invoke(main, [*args, "--every", "8", "--sample-steps", "1"])
    assert other.exit_code == 2 and "another planner or other settings" in other.output

    sets = ["policy.goal_source=planner", f"policy.goal_cache={tmp_path / 'goals'}", "policy.goal_flow=channels"]
    sets += ["policy.real_goal_fraction=0.25", "policy.goal_augment=0.5"]
    train = ["train", "policy", "--episodes", str(eps), "--run-dir", str(tmp_path / "policy")]
    result = CliRunner().invoke(main, [*train, *tiny.args(*sets, policy="goal-diffusion"), "--steps", "1"])
    assert result.exit_code == 0, result.output
    data = json.loads((tmp_path / "policy" / "train" / "policy" / "data.json").read_text())
    assert data["goals"]["cache_key"] == c.key and data["goals"]["planner"] == str(run.resolve())
    assert data["goals"]["real_fraction"] == 0.25 and data["goals"]["augment"] == 0.5
