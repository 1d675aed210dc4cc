"""``teleop replay`` with a simulator (a small fake one that follows commands) and the CLI end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from pydantic import Field

from cogrobot.cli import main
from cogrobot.core import ComponentConfig, Observation, Simulator
from cogrobot.data.episodes import read_episode
from cogrobot.plugins.embodiment_realman import RealmanEmbodiment
from cogrobot.teleop import Retargeter, TeleopConfig, replay
from cogrobot.teleop.synthetic import recording_from_joints, wave_trajectory


class FollowSim(Simulator):
    """Joints reach each command exactly; the image encodes the step count so frames can be told apart."""

    name = "follow-sim"
    tasks = {"wave": "wave both arms"}

    class Config(ComponentConfig):
        task: str = Field("wave", description="Task.")
        camera: str = Field("front", description="Camera name.")
        control_freq: int = Field(60, description="Control steps per second.")

    def __init__(self, config=None, start=None):
        super().__init__(config)
        self.start = start
        self.q, self.steps, self.failure = None, 0, None

    instruction = property(lambda self: self.tasks[self.config.task])
    embodiment = property(lambda self: "realman")
    control_hz = property(lambda self: float(self.config.control_freq))

    def _obs(self):
        img = np.full((16, 16, 3), self.steps % 256, np.uint8)
        return Observation(img, self.q.copy())

    def reset(self, seed):
        self.q, self.steps = self.start.copy(), 0
        return self._obs()

    def step(self, action):
        self.q, self.steps = np.asarray(action, np.float32).copy(), self.steps + 1
        return self._obs()

    def success(self):
        return self.steps > 0

    def expert(self):
        raise NotImplementedError("not needed here")


@pytest.fixture(scope="module")
def emb():
    return RealmanEmbodiment()


def test_replay_drives_simulator_and_records_its_frames(emb):
    q = wave_trajectory(emb, 12, amplitude=0.2, seed=3)
    start = q[0] + 0.3  # the simulator starts elsewhere: the arms are moved to the first sample first
    cfg = TeleopConfig(engage_steps=5)
    sim = FollowSim(start=start)
    ep, stats = replay(recording_from_joints(emb, q, cfg), emb, cfg, sim=sim)
    assert len(ep) == 5 + 11 and ep.cameras == ["front"] and ep.instruction == "wave both arms"
    np.testing.assert_array_equal(ep.camera()[:, 0, 0, 0], np.arange(16))  # one frame per step, in order
    np.testing.assert_allclose(ep.qpos[0], start)  # first row: the simulator's state before any command
    np.testing.assert_allclose(ep.qpos[1:], ep.action[:-1], atol=1e-6)  # IK seeded with the measured joints
    assert stats.rejected_step == {"left": 0, "right": 0} and ep.attrs["success"] is True
    assert ep.attrs["sim"] is True and ep.attrs["engage_steps"] == 5


def test_samples_resampled_to_the_simulator_rate(emb):
    q = wave_trajectory(emb, 13, amplitude=0.2)  # 0.2 s at 60 Hz
    rec = recording_from_joints(emb, q)
    sim = FollowSim({"control_freq": 25}, start=q[0])
    cfg = TeleopConfig(engage_steps=1)
    ep, _ = replay(rec, emb, cfg, sim=sim)
    assert ep.fps == 25 and ep.attrs["samples_used"] == 6  # ticks at 0, 0.04, ..., 0.2 s
    # each tick used the sample nearest in time: 0, 2 (0.033 s ~ 0.04), 5, 7, 10, 12
    np.testing.assert_allclose(ep.action[1:, 7], q[[2, 5, 7, 10, 12], 7], atol=1e-5)
    ep, _ = replay(rec, emb, TeleopConfig(engage_steps=1, stride=4), sim=FollowSim(start=q[0]))
    assert ep.fps == 15 and ep.attrs["samples_used"] == 4


def test_simulator_failure_ends_replay_with_reason(emb):
    q = wave_trajectory(emb, 6, amplitude=0.2)

    class Unstable(FollowSim):
        def step(self, action):
            obs = super().step(action)
            if self.steps == 3:
                self.failure = "NaN in qpos"
            return obs

    ep, _ = replay(recording_from_joints(emb, q), emb, TeleopConfig(engage_steps=2), sim=Unstable(start=q[0]))
    assert len(ep) == 3 and ep.attrs["failure"] == "NaN in qpos" and ep.attrs["success"] is False


def test_cli_example_then_replay(tmp_path):
    runner = CliRunner()
    rec = tmp_path / "demo.jsonl"
    res = runner.invoke(main, ["teleop", "example", "--embodiment", "realman", "--out", str(rec), "--steps", "8"])
    assert res.exit_code == 0, res.output
    out = tmp_path / "episodes"
    args = ["teleop", "replay", str(rec), "--embodiment", "realman", "--out", str(out), "--image-size", "32"]
    res = runner.invoke(main, args)
    assert res.exit_code == 0, res.output
    assert "8 executed, 0 rejected" in res.output
    ep = read_episode(out / "demo.hdf5")
    assert len(ep) == 8 and ep.embodiment == "realman" and ep.instruction == "wave both arms"
    assert ep.cameras == ["kinematic_sketch"] and json.loads(ep.attrs["teleop_stats"])["samples"] == 8
    # refuses to overwrite; --force does
    res = runner.invoke(main, args)
    assert res.exit_code == 2 and "pass --force" in res.output
    assert runner.invoke(main, [*args, "--force"]).exit_code == 0


def test_cli_reports_bad_line_and_bad_choices(tmp_path):
    runner = CliRunner()
    rec = tmp_path / "bad.jsonl"
    rec.write_text(
        '{"t": 0, "left": null}\n{"t": 0.1, "left": {"wrist": [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]], '
        '"thumb_tip": [0,0,0], "index_tip": [0,0,0]}}\n'
    )
    res = runner.invoke(main, ["teleop", "replay", str(rec), "--embodiment", "realman", "--out", str(tmp_path)])
    assert res.exit_code == 2
    assert f"{rec}:2: left wrist is not a rigid transform" in res.output and len(res.output.strip().splitlines()) == 1
    good = tmp_path / "good.jsonl"
    good.write_text('{"t": 0, "left": null}\n')
    res = runner.invoke(main, ["teleop", "replay", str(good), "--embodiment", "nope", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "unknown embodiment 'nope'" in res.output and "realman" in res.output
    res = runner.invoke(main, ["teleop", "replay", str(good), "--out", str(tmp_path)])
    assert res.exit_code == 2 and "give --embodiment" in res.output
    res = runner.invoke(main, ["teleop", "replay", str(good), "--embodiment", "realman", "--task", "x", "--out", "o"])
    assert res.exit_code == 2 and "--task and --sim-set need --sim" in res.output


def test_reference_measured_seeds_from_the_measured_joints(emb):
    from cogrobot.teleop import Retargeter

    q = wave_trajectory(emb, 3, amplitude=0.2)
    rec = recording_from_joints(emb, q)
    lagging = q[1].copy()
    lagging[:7] -= 0.3  # the measured left arm lags the command by more than max_step
    by_command = Retargeter(emb, TeleopConfig())
    by_command.engage(rec.samples[0], q[0])
    by_command.step(rec.samples[1], measured=lagging)
    by_measured = Retargeter(emb, TeleopConfig(reference="measured"))
    by_measured.engage(rec.samples[0], q[0])
    held = by_measured.step(rec.samples[1], measured=lagging)
    assert by_command.stats.rejected_step["left"] == 0
    assert by_measured.stats.rejected_step["left"] == 1
    np.testing.assert_allclose(held[:7], lagging[:7])  # a rejected arm holds the measured joints


@pytest.mark.slow
def test_replay_into_robosuite(tmp_path):
    """The real robosuite simulator and its panda-pair embodiment (about a minute on a shared CPU)."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from cogrobot.registry import get_registry

    reg = get_registry()
    sim = reg.build("simulator", "robosuite", {"task": "two-arm-lift", "image_size": 32})
    emb = reg.build("embodiment", sim.embodiment, {})
    q = wave_trajectory(emb, 45, amplitude=0.2)
    try:
        ep, stats = replay(recording_from_joints(emb, q), emb, TeleopConfig(engage_steps=10), sim=sim, sim_seed=1)
    finally:
        sim.close()
    assert ep.fps == 20 and ep.attrs["samples_used"] == 15 and len(ep) == 10 + 14  # 45 samples at 60 Hz -> 20 Hz
    assert stats.rejected_step == {"left": 0, "right": 0} and stats.ik_failed == {"left": 0, "right": 0}
    frames = ep.camera("frontview")
    assert frames.std() > 10 and np.abs(frames[-1].astype(int) - frames[0]).mean() > 1  # the arms moved
    # the simulator's joints follow the commands (PD lag only)
    assert np.abs(ep.qpos[11:, :7] - ep.action[10:-1, :7]).max() < 0.3


def test_sketch_is_the_right_way_up_and_left_is_blue(emb):
    from cogrobot.teleop.sketch import render_sketch

    img = render_sketch(emb, np.zeros((1, 16), np.float32), size=64)[0].astype(int)
    red = np.argwhere((img[..., 0] > 180) & (img[..., 2] < 100))  # right arm
    blue = np.argwhere((img[..., 2] > 180) & (img[..., 0] < 100))  # left arm
    grey = np.argwhere((np.abs(img - 180) < 5).all(-1))  # ground line
    # arms stand straight up at zero joints: their pixels reach the top, the ground line is near the bottom
    assert red[:, 0].min() < 16 and blue[:, 0].min() < 16 and grey[:, 0].min() > 40
    # seen from the front, the robot's left arm (+y) is on the image's right
    assert blue[:, 1].mean() > red[:, 1].mean()


def test_cli_warns_when_an_arm_mostly_holds(tmp_path):
    runner = CliRunner()
    rec = tmp_path / "r.jsonl"
    assert (
        runner.invoke(
            main, ["teleop", "example", "--embodiment", "realman", "--out", str(rec), "--steps", "4"]
        ).exit_code
        == 0
    )
    args = ["teleop", "replay", str(rec), "--embodiment", "realman", "--out", str(tmp_path), "--image-size", "16"]
    res = runner.invoke(main, [*args, "--set", "max_step=0.0000001"])  # every step after engaging is refused
    assert res.exit_code == 0 and "warning: the left arm executed only 1 of 4 samples" in res.output


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b'{"t": 0, "left": null}\n{"t": 0.1, "left": null, "x": "caf\xe9"}\n', ":2: not UTF-8 text (byte 0xe9)"),
        (b'{"t": 0, "left": null}\n{"t": NaN, "left": null}\n', ":2: sample 1: 't' must be a finite number"),
    ],
)
def test_cli_reports_undecodable_file_and_non_finite_time_on_one_line(tmp_path, content, message):
    rec = tmp_path / "bad.jsonl"
    rec.write_bytes(content)
    args = ["teleop", "replay", str(rec), "--embodiment", "realman", "--instruction", "x", "--out", str(tmp_path)]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 2 and f"{rec}{message}" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and not list(tmp_path.glob("*.hdf5"))


def _count_ik_iterations(monkeypatch) -> list[int]:
    """Patch the IK solver to record, per solve, iterations x parallel retries (the work it did)."""
    import pytorch_kinematics as pk

    work, solve = [], pk.PseudoInverseIK.solve

    def counting(self, target):
        sol = solve(self, target)
        work.append(sol.iterations * self.num_retries)
        return sol

    monkeypatch.setattr(pk.PseudoInverseIK, "solve", counting)
    return work


def _out_of_reach(rec, samples: slice, shift=(3.0, 0.0, 0.0)):
    """``rec`` with both wrists of ``samples`` moved ``shift`` metres (3 m: beyond any built-in arm's reach)."""
    from cogrobot.teleop.recording import HandSample

    for s in rec.samples[samples]:
        for arm, h in s.hands.items():
            wrist = h.wrist.copy()
            wrist[:3, 3] += shift
            s.hands[arm] = HandSample(wrist, h.thumb_tip + shift, h.index_tip + shift)
    return rec


@pytest.mark.parametrize("budget", [None, 5])
def test_unreachable_samples_cost_a_bounded_number_of_ik_iterations(emb, monkeypatch, budget):
    n = 10
    q = wave_trajectory(emb, 2 + n + 4, amplitude=0.2, seed=3)
    rec = _out_of_reach(recording_from_joints(emb, q), slice(2, 2 + n))
    cfg = TeleopConfig() if budget is None else TeleopConfig(ik_iterations=budget)
    rt = Retargeter(emb, cfg)
    rt.engage(rec.samples[0], q[0])
    good = rt.step(rec.samples[1])
    work = _count_ik_iterations(monkeypatch)
    for s in rec.samples[2 : 2 + n]:
        held = rt.step(s)
    assert rt.stats.ik_failed == {"left": n, "right": n}
    # each unreachable arm-sample is solved from the current joints alone within the budget
    assert len(work) == 2 * n, f"{len(work)} IK solves, {sum(work)} iterations x retries: {work}"
    assert sum(work) <= 2 * n * cfg.ik_iterations
    arms = np.r_[0:7, 8:15]
    np.testing.assert_array_equal(held[arms], good[arms])  # the arms held the last good command
    for s in rec.samples[2 + n :]:  # the hands come back: tracking resumes from the held joints
        rt.step(s)
    assert rt.stats.executed == {"left": 2 + 4, "right": 2 + 4}


def test_ik_budget_leaves_reachable_replays_unchanged(emb, monkeypatch):
    # fast motion (0.5 s period: IK takes up to 7 iterations a sample) and slow: bounded IK == the full IK, bit for bit
    for q in (wave_trajectory(emb, 30, amplitude=0.2, period_s=0.5, seed=1), wave_trajectory(emb, 30, seed=2)):
        rec = recording_from_joints(emb, q)
        bounded, stats = replay(rec, emb, instruction="x", initial_qpos=q[0])
        with monkeypatch.context() as m:
            m.setattr(emb, "ik_near", lambda arm, target, seed, max_iterations: emb.ik(arm, target, seed))
            full, _ = replay(rec, emb, instruction="x", initial_qpos=q[0])
        assert stats.executed == {"left": 30, "right": 30}
        np.testing.assert_array_equal(bounded.action, full.action)
