"""Closed-loop evaluation: protocol, matched seeds, failures counted with reasons, oracle goals."""

import json

import numpy as np
import pytest

from cogrobot.config import ClosedLoopConfig
from cogrobot.control.closed_loop import evaluate, wilson_interval
from cogrobot.control.planner import OraclePlanner, Plan, Planner
from cogrobot.core import Expert, Observation


class LineSim:
    """Both 'arms' must push qpos[0] past 1.0; the frame's brightness shows qpos[0]."""

    instruction = "push"
    tasks = {"push": "push"}

    def __init__(self):
        self.q = np.zeros(14, np.float32)
        self.resets = []

    def _obs(self):
        img = np.full((8, 8, 3), int(np.clip(self.q[0] * 100, 0, 255)), np.uint8)
        return Observation(img, self.q.copy())

    def reset(self, seed):
        self.resets.append(seed)
        self.q = np.zeros(14, np.float32)
        self.q[0] = (seed % 7) / 10  # the initial state depends on the seed
        return self._obs()

    def step(self, action):
        self.q = np.asarray(action, np.float32)
        return self._obs()

    def success(self):
        return bool(self.q[0] > 1.0)

    def expert(self):
        class Push(Expert):
            def reset(self, sim):
                pass

            def act(self, obs):
                return None if obs.qpos[0] > 1.05 else obs.qpos + np.r_[0.1, np.zeros(13)].astype(np.float32)

        return Push()


class StepController:
    """Moves toward the goal frame's brightness (a stand-in for a trained policy); can be told to fail."""

    def __init__(self, fail=None):
        self.fail, self.needs_plan = fail, True

    def reset(self, seed, instruction=None):
        self.seed, self.t, self.instruction = seed, 0, instruction

    def act(self, obs, goal):
        self.t += 1
        assert self.instruction == LineSim.instruction, "rollout must reset the controller with the task's instruction"
        if self.fail == "nan" and self.seed % 2:
            return np.full(14, np.nan, np.float32)
        if self.fail == "raise" and self.seed % 3 == 0:
            raise RuntimeError("policy exploded")
        target = goal[0, 0, 0] / 100 if goal is not None else obs.qpos[0] + 0.1
        return obs.qpos + np.r_[0.2 * np.sign(target - obs.qpos[0] + 1e-6), np.zeros(13)].astype(np.float32)


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)


def test_protocol_matched_seeds_and_report(tmp_path):
    sim, cfg = LineSim(), ClosedLoopConfig(seeds=3, runs=2, max_steps=20, animations=1, first_env_seed=0)
    summary = evaluate(sim, StepController, OraclePlanner(frames=5, frame_interval=2), cfg, tmp_path, progress=False)
    envs = [e["env_seed"] for e in summary["episodes_detail"]]
    assert envs == [0, 1, 1000, 1001, 2000, 2001]
    assert ClosedLoopConfig().first_env_seed >= 100_000  # by default never a demonstration's seed (they count from 0)
    assert summary["episodes"] == 6 and summary["success_rate"] == 1.0 and summary["per_seed"] == [1.0, 1.0, 1.0]
    assert summary["std"] == 0.0 and summary["wilson_95"][1] == 1.0
    on_disk = json.loads((tmp_path / "eval.json").read_text())
    assert on_disk["successes"] == 6
    assert (tmp_path / summary["animations"][0]).stat().st_size > 0
    html = (tmp_path / "report.html").read_text()
    assert "seed 0, run 0 (success)" in html and html.count("data:image/gif;base64") == 1
    assert set(summary["seconds_per_step"]) == {"flow", "video", "policy", "simulator"}


@pytest.mark.parametrize(("fail", "reason", "count"), [("nan", "FloatingPointError", 2), ("raise", "RuntimeError", 2)])
def test_failures_end_the_episode_and_are_counted(fail, reason, count, tmp_path):
    cfg = ClosedLoopConfig(seeds=2, runs=3, max_steps=20, animations=0)
    summary = evaluate(LineSim(), lambda: StepController(fail), OraclePlanner(5, 2), cfg, None, progress=False)
    assert summary["episodes"] == 6, "the evaluation must go on after a failed episode"
    assert summary["failures"] == {reason: count}
    failed = [e for e in summary["episodes_detail"] if not e["success"]]
    assert all(e["reason"].startswith(reason) for e in failed) and len(failed) == count


def test_planner_failure_is_an_episode_failure():
    class Broken(Planner):
        def reset(self, seed, sim):
            pass

        def plan(self, frame, instruction, step) -> Plan:
            raise ValueError("generator produced NaN")

    summary = evaluate(
        LineSim(), StepController, Broken(), ClosedLoopConfig(seeds=1, runs=2, animations=0), progress=False
    )
    assert summary["successes"] == 0 and summary["failures"] == {"ValueError": 2}


def test_oracle_goals_come_from_the_expert_rollout_of_the_same_seed():
    sim = LineSim()
    oracle = OraclePlanner(frames=4, frame_interval=3)
    oracle.reset(2, sim)
    assert sim.resets == [2, 2], "the oracle must leave the simulator reset to the same seed"
    plan = oracle.plan(sim._obs().image, "push", step=1)
    brightness = plan.frames[:, 0, 0, 0].astype(int)
    assert plan.frames.shape == (4, 8, 8, 3)
    # frame j is the expert's frame at step 1 + 3j, the last one held at the end of the demo (9 steps)
    assert np.abs(brightness[1:] - [(0.2 + 0.1 * k) * 100 for k in (4, 7, 9)]).max() <= 1


def test_eval_table_from_eval_json(tmp_path):
    from click.testing import CliRunner

    from cogrobot.cli import main
    from cogrobot.io import write_json

    def summary(task, planner, per_seed):
        wins = int(sum(per_seed) * 2)
        return {
            "task": task, "planner": planner, "policy_type": "goal-diffusion", "per_seed": per_seed,
            "mean": float(np.mean(per_seed)), "std": float(np.std(per_seed, ddof=1)),
            "successes": wins, "episodes": 2 * len(per_seed),
        }  # fmt: skip

    write_json(tmp_path / "a" / "eval.json", summary("lift", "oracle", [1.0, 0.5]))
    write_json(tmp_path / "b.json", summary("cube", "oracle", [0.0, 0.0]))
    args = ["eval-table", str(tmp_path / "a"), str(tmp_path / "b.json"), "--out", str(tmp_path / "t.md")]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    assert "| Method | lift | cube |" in res.output
    assert "| goal-diffusion / oracle | 75.0 ± 35.4 (3/4; 30-95) | 0.0 ± 0.0 (0/4; 0-49) |" in res.output
    assert (tmp_path / "t.md").read_text() == res.output
    bad = CliRunner().invoke(main, ["eval-table", str(tmp_path / "a"), "--label", "x", "--label", "y"])
    assert bad.exit_code != 0 and "--label given 2 times for 1 evaluations" in bad.output


def test_eval_table_runs_takes_the_episodes_a_shorter_evaluation_makes(tmp_path):
    """``eval-table --runs 2`` of a 3 x 4 evaluation is the 3 x 2 evaluation's table (the paper's 20 trials from a
    10 x 10); more runs than it has, or none, is a one-line error."""
    from click.testing import CliRunner

    from cogrobot.cli import main
    from cogrobot.control.closed_loop import first_runs
    from cogrobot.io import write_json

    def run(runs):
        cfg = ClosedLoopConfig(seeds=3, runs=runs, max_steps=20, animations=0, first_env_seed=0)
        summary = evaluate(LineSim(), lambda: StepController("raise"), OraclePlanner(5, 2), cfg, None, progress=False)
        write_json(tmp_path / f"r{runs}" / "eval.json", {**summary, "task": "push"})  # as cogrobot eval writes it
        return summary

    big, small = run(4), run(2)
    cut = first_runs(big, 2)
    assert 0 < small["successes"] < small["episodes"], "the runs differ: a real check"
    keys = ("episodes", "successes", "success_rate", "per_seed", "mean", "std", "wilson_95", "failures")
    for key in (*keys, "episodes_detail"):
        assert cut[key] == small[key], key
    assert cut["first_runs"] == {"runs": 2, "of": 4, "compile_alone": "off"}  # no video planner: no plans
    failed = {**big, "compile_failed": "RuntimeError: no compiler"}
    assert first_runs(failed, 2)["compile_failed"] == failed["compile_failed"], "the whole evaluation's, kept"
    older = {k: v for k, v in big.items() if k != "compile_failed"}  # an eval.json from before it was recorded
    assert "compile_failed" not in first_runs(older, 2), "claims nothing the file did not"
    shown = ["rollout_seed0_run0.gif", "rollout_seed0_run3.gif"]
    assert first_runs({**big, "animations": shown}, 2)["animations"] == shown[:1], "only the runs kept"
    video = {**big, "planner": "video", "max_steps": 20, "replan_every": 8}  # 3 seeds x 4 runs x 3 plans: 36
    assert first_runs({**video, "compile": "on"}, 2)["first_runs"]["compile_alone"] == "off"
    write_json(tmp_path / "compiled" / "eval.json", {**video, "task": "push", "compile": "on"})
    res = CliRunner().invoke(main, ["eval-table", str(tmp_path / "compiled"), "--runs", "2"])
    assert res.exit_code == 0 and "ran its DiT with compile on; 'cogrobot eval --runs 2' alone would choose off" in (
        res.output
    )
    table = CliRunner().invoke(main, ["eval-table", str(tmp_path / "r4"), "--runs", "2"])
    direct = CliRunner().invoke(main, ["eval-table", str(tmp_path / "r2")])
    assert table.exit_code == 0 and table.output == direct.output and "(4/6;" in direct.output
    for bad in ("5", "0"):
        res = CliRunner().invoke(main, ["eval-table", str(tmp_path / "r4"), "--runs", bad])
        assert res.exit_code == 2 and f"--runs {bad}, but it has 4 runs of each seed (1..that)" in res.output


def test_eval_table_paired_difference_to_a_baseline(tmp_path):
    from click.testing import CliRunner

    from cogrobot.cli import main
    from cogrobot.io import write_json

    def summary(per_seed, first_env=100000):
        detail = [{"seed": s, "run": r, "env_seed": first_env + 1000 * s + r} for s in range(3) for r in range(2)]
        return {
            "task": "lift", "planner": "p", "policy_type": "x", "per_seed": per_seed, "episodes_detail": detail,
            "mean": float(np.mean(per_seed)), "std": float(np.std(per_seed, ddof=1)),
            "successes": int(sum(per_seed) * 2), "episodes": 6,
        }  # fmt: skip

    write_json(tmp_path / "dp.json", summary([0.0, 0.5, 0.5]))
    write_json(tmp_path / "ours.json", summary([0.5, 1.0, 1.0]))
    write_json(tmp_path / "other-seeds.json", summary([1.0, 1.0, 1.0], first_env=5))
    run = CliRunner().invoke
    res = run(main, ["eval-table", str(tmp_path / "dp.json"), str(tmp_path / "ours.json"),
                     "--label", "DP", "--label", "ours", "--baseline", "DP"])  # fmt: skip
    assert res.exit_code == 0, res.output
    # every seed +50 points: mean +50, zero spread, so the interval is the point
    assert "| ours | +50.0 [+50.0, +50.0] |" in res.output
    res = run(main, ["eval-table", str(tmp_path / "dp.json"), str(tmp_path / "other-seeds.json"),
                     "--label", "DP", "--label", "o", "--baseline", "DP"])  # fmt: skip
    assert res.exit_code == 2 and "matched initial states" in res.output
    res = run(main, ["eval-table", str(tmp_path / "dp.json"), "--label", "DP", "--baseline", "dp"])
    assert res.exit_code == 2 and "--baseline 'dp' is not a row; rows: DP" in res.output
    # two training seeds of each row: pooled (they used to overwrite each other), paired evaluation by evaluation
    write_json(tmp_path / "dp1.json", summary([0.5, 0.5, 1.0]))
    write_json(tmp_path / "ours1.json", summary([0.5, 0.5, 1.0]))
    both = [str(tmp_path / f) for f in ("dp.json", "dp1.json", "ours.json", "ours1.json")]
    res = run(main, ["eval-table", *both, "--label", "DP", "--label", "DP", "--label", "ours", "--label", "ours",
                     "--baseline", "DP"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "| ours | 75.0 ± 27.4 (9/12; " in res.output and "2 evaluations pooled)" in res.output  # 5 + 4 of 6 + 6
    assert "| ours | +25.0 [-3.7, +53.7] |" in res.output  # blocks +50, +50, +50, 0, 0, 0: t over 6 blocks
    res = run(main, ["eval-table", *both[:3], "--label", "DP", "--label", "DP", "--label", "ours", "--baseline", "DP"])
    assert res.exit_code == 2 and "pairs pooled evaluations one by one: 1 evaluations against 2" in res.output
    res = run(main, ["eval-table", str(tmp_path / "dp.json"), str(tmp_path / "dp1.json")])  # default labels
    assert "| x / p | 33.3 ± 28.9 (2/6;" in res.output and "| x / p (2) |" in res.output, "not pooled: made unique"
    from cogrobot.control.closed_loop import success_table
    from cogrobot.core.errors import ConfigError

    def bare(per_seed):  # no episodes_detail: only the counts can be checked
        return {"task": "lift", "per_seed": per_seed, "successes": 0, "episodes": len(per_seed),
                "mean": float(np.mean(per_seed)), "std": 0.0}  # fmt: skip

    with pytest.raises(ConfigError, match=r"seeds per evaluation differ: \[2, 4\] against the baseline's \[4, 2\]"):
        success_table([bare([0, 1]), bare([0, 1, 1, 1]), bare([0, 0, 0, 0]), bare([1, 1])],
                      ["ours", "ours", "DP", "DP"], "DP")  # fmt: skip


# -- cogrobot eval --workers: episodes in worker processes -----------------------------------------
PLUGINS = "closed_loop_plugins"  # tests/closed_loop_plugins.py, importable by name in a worker


def _registry():
    from cogrobot.registry import BUILTIN_MODULES, Registry

    return Registry(builtins=(*BUILTIN_MODULES, PLUGINS), entry_points=False)


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
    """An untrained tiny diffusion policy for the 14-joint ALOHA: its rollouts are arbitrary, but deterministic."""
    from cogrobot import checkpoint
    from cogrobot.policy.model import TINY
    from cogrobot.registry import get_registry

    path = tmp_path_factory.mktemp("policy") / "model"
    checkpoint.save(get_registry().build("policy", "diffusion-policy", TINY, action_dim=14, state_dim=14), path)
    return path


def test_workers_give_exactly_the_serial_results(tiny_policy, tmp_path):
    """``cogrobot eval --workers 2`` and ``--workers 1``: the same eval.json episodes, the same animation."""
    from click.testing import CliRunner

    from cogrobot.cli import main

    args = ["eval", "--sim", "aloha", "--task", "transfer-cube", "--policy", str(tiny_policy), "--seeds", "2"]
    args += ["--runs", "2", "--max-steps", "12", "--animations", "1", "--first-env-seed", "0", "--set", "image_size=16"]
    runs = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        result = CliRunner().invoke(main, [*args, "--out", str(out), "--workers", str(workers)])
        assert result.exit_code == 0, result.output
        summary = json.loads((out / "eval.json").read_text())
        runs[workers] = (summary, (out / summary["animations"][0]).read_bytes())
    (serial, gif1), (parallel, gif2) = runs[1], runs[2]
    assert parallel["workers"] == 2 and serial["workers"] == 1
    assert parallel["episodes_detail"] == serial["episodes_detail"]
    digests = {e["actions_sha1"] for e in serial["episodes_detail"]}
    assert len(digests) == 4 and "" not in digests, "every episode took its own actions"
    assert parallel["per_seed"] == serial["per_seed"] and parallel["failures"] == serial["failures"]
    assert gif1 == gif2, "the animation of seed 0 run 0 shows the same frames"


def test_a_crashed_worker_fails_its_episode_and_the_rest_go_on(tmp_path):
    from cogrobot import checkpoint
    from cogrobot.control.trained import evaluate_trained

    registry = _registry()
    checkpoint.save(registry.build("policy", "push-forward"), tmp_path / "policy")
    cfg = ClosedLoopConfig(seeds=3, runs=2, max_steps=12, animations=0, first_env_seed=0)
    args = (registry, "push-line", {"crash_on": [1000]}, tmp_path / "policy", None, cfg, tmp_path / "eval")
    summary, _ = evaluate_trained(*args, workers=2, progress=False)
    by_env = {e["env_seed"]: e for e in summary["episodes_detail"]}
    assert list(by_env) == [0, 1, 1000, 1001, 2000, 2001]
    crashed = by_env.pop(1000)
    assert crashed["reason"] == "WorkerCrashed: the worker process died (exit code 3) during this episode"
    assert all(e["success"] for e in by_env.values()), "the replacement worker and the other one finished the rest"
    assert summary["failures"] == {"WorkerCrashed": 1} and summary["successes"] == 5
    serial, _ = evaluate_trained(*args[:2], {}, *args[3:], workers=1, progress=False)
    assert [e for e in serial["episodes_detail"] if e["env_seed"] != 1000] == list(by_env.values())


@pytest.mark.parametrize("workers", [1, 2])
def test_every_episode_runs_under_the_compile_mode_decided_before_the_first(workers, tmp_path, monkeypatch):
    """The parent decides the DiT's compile mode once (a switch mid-evaluation made session 12's episodes depend on
    the machine's load); workers follow it whatever environment their fork server started with; eval.json says."""
    from types import SimpleNamespace

    from cogrobot import checkpoint
    from cogrobot.control.closed_loop import EvalSpec
    from cogrobot.control.trained import evaluate_trained

    registry = _registry()
    checkpoint.save(registry.build("policy", "push-forward"), tmp_path / "policy")
    cfg = ClosedLoopConfig(seeds=2, runs=2, max_steps=12, animations=0, first_env_seed=0)
    for mode, expected in (("on", "on"), (None, "off")):  # set by --compile; auto, with a policy that never plans
        if mode is None:
            monkeypatch.delenv("COGROBOT_COMPILE", raising=False)
        else:
            monkeypatch.setenv("COGROBOT_COMPILE", mode)
        summary, _ = evaluate_trained(registry, "push-line", {"expect_compile": expected}, tmp_path / "policy", None,
                                      cfg, tmp_path / f"eval-{expected}", workers=workers, progress=False)  # fmt: skip
        assert summary["compile"] == expected and summary["successes"] == 4, summary["failures"]
        assert summary["compile_failed"] is None
    # a compile that failed (the plans then ran eagerly) is recorded, not hidden, in this process or a worker
    from cogrobot import runtime

    monkeypatch.setitem(runtime._COMPILE_FAILURE, "why", None)
    monkeypatch.setenv("COGROBOT_COMPILE", "on")
    out = tmp_path / "eval-failed"
    summary, _ = evaluate_trained(registry, "push-line", {"compile_fails": True}, tmp_path / "policy", None, cfg, out,
                                  workers=workers, progress=False)  # fmt: skip
    assert summary["compile_failed"].startswith("RuntimeError: no compiler (process ")
    assert (runtime.compile_failure() is None) == (workers > 1), "a worker's failure stays in the worker"
    assert json.loads((out / "eval.json").read_text())["compile_failed"] == summary["compile_failed"]
    monkeypatch.setenv("COGROBOT_COMPILE", "off")  # nothing was compiled: no failure to report, whatever came before
    summary, _ = evaluate_trained(registry, "push-line", {"compile_fails": True}, tmp_path / "policy", None, cfg,
                                  tmp_path / "eval-off", workers=workers, progress=False)  # fmt: skip
    assert summary["compile"] == "off" and summary["compile_failed"] is None
    # a direct run_episodes caller: its own mode, not the one its fork server may have started with ('on' above)
    from cogrobot.control.parallel import run_episodes

    for mode in ("off", None):
        if mode is None:
            monkeypatch.delenv("COGROBOT_COMPILE", raising=False)
        else:
            monkeypatch.setenv("COGROBOT_COMPILE", mode)
        spec = EvalSpec("push-line", {"expect_compile": "off"}, str(tmp_path / "policy"))
        assert all(r.success for _, r in run_episodes(spec, cfg, workers, registry)), "every episode under 'off'"
    # auto: from the most plans the evaluation can make, seeds x runs x ceil(max_steps / replan_every)
    goal, video = SimpleNamespace(uses_goal=True), EvalSpec("push-line", {}, "p", "runs/video")
    big = ClosedLoopConfig(seeds=10, runs=10, max_steps=300, replan_every=16)  # 1900 plans
    small = ClosedLoopConfig(seeds=2, runs=2, max_steps=300, replan_every=16)  # 76
    assert video.planned_compile(big, goal) == "on" and video.planned_compile(small, goal) == "off"
    assert EvalSpec("push-line", {}, "p", "oracle").planned_compile(big, goal) == "off", "the oracle samples no DiT"
    assert video.planned_compile(big, SimpleNamespace(uses_goal=False)) == "off", "a goal-free policy never plans"
    assert EvalSpec("push-line", {}, "p", "runs/video", compile="off").planned_compile(big, goal) == "off"


def test_workers_that_keep_crashing_fail_the_remaining_episodes(tmp_path):
    from cogrobot import checkpoint
    from cogrobot.control.closed_loop import EvalSpec
    from cogrobot.control.parallel import run_episodes

    registry = _registry()
    checkpoint.save(registry.build("policy", "push-forward"), tmp_path / "policy")
    cfg = ClosedLoopConfig(seeds=1, runs=3, max_steps=5, first_env_seed=0)
    spec = EvalSpec("push-line", {"crash_on": [0, 1, 2]}, str(tmp_path / "policy"))
    reasons = dict((i, r.reason) for i, r in run_episodes(spec, cfg, 1, registry))  # one worker, one replacement
    assert reasons[0] == reasons[1] == "WorkerCrashed: the worker process died (exit code 3) during this episode"
    assert reasons[2] == "WorkerCrashed: no worker left (1 replacements used up, the last: exit code 3)"


def test_a_worker_that_cannot_start_stops_the_evaluation_and_early_stops_end_the_workers(tmp_path):
    import multiprocessing

    from cogrobot import checkpoint
    from cogrobot.control.closed_loop import EvalSpec
    from cogrobot.control.parallel import run_episodes
    from cogrobot.core.errors import ConfigError

    registry = _registry()
    checkpoint.save(registry.build("policy", "push-forward"), tmp_path / "policy")
    cfg = ClosedLoopConfig(seeds=2, runs=2, max_steps=12, first_env_seed=0)
    with pytest.raises(ConfigError, match="asked to fail"):
        list(run_episodes(EvalSpec("push-line", {"fail_init": True}, str(tmp_path / "policy")), cfg, 2, registry))
    assert not multiprocessing.active_children()
    episodes = run_episodes(EvalSpec("push-line", {}, str(tmp_path / "policy")), cfg, 2, registry)
    index, first = next(episodes)
    assert first.success and 0 <= index < 4
    episodes.close()  # what Ctrl-C in the consumer does too: the workers are terminated, none is left behind
    assert not multiprocessing.active_children()


def test_a_killed_evaluation_resumes_from_its_journal_with_the_uninterrupted_results(tmp_path, monkeypatch):
    """``cogrobot eval`` journals each finished episode (OUT/episodes.jsonl); run again after a kill it runs only
    the rest (and the animated ones, whose frames the journal does not keep), in this process or in workers, and
    writes the eval.json an uninterrupted evaluation writes. A journal of other weights or settings is refused."""
    from closed_loop_plugins import PushLine

    from cogrobot import checkpoint
    from cogrobot.control.trained import evaluate_trained
    from cogrobot.core.errors import ConfigError

    registry = _registry()
    checkpoint.save(registry.build("policy", "push-forward"), tmp_path / "policy")
    cfg = ClosedLoopConfig(seeds=3, runs=2, max_steps=12, animations=1, first_env_seed=0)

    def run(out, workers=1, config=cfg):
        return evaluate_trained(registry, "push-line", {}, tmp_path / "policy", None, config, out, workers=workers,
                                progress=False)[0]  # fmt: skip

    whole = run(tmp_path / "whole")
    assert not (tmp_path / "whole" / "episodes.jsonl").exists(), "removed once eval.json holds every episode"
    resets, reset = [], PushLine.reset

    def killed_at(stop):
        def fake(self, seed):
            if seed == stop:
                raise KeyboardInterrupt  # a kill between two episodes
            resets.append(seed)
            return reset(self, seed)

        return fake

    for workers in (1, 2):
        out = tmp_path / f"killed-w{workers}"
        monkeypatch.setattr(PushLine, "reset", killed_at(1001))  # the 4th episode: 0, 1, 1000 are done
        with pytest.raises(KeyboardInterrupt):
            run(out)
        assert not (out / "eval.json").exists() and len((out / "episodes.jsonl").read_text().splitlines()) == 4
        with open(out / "episodes.jsonl", "a") as f:
            f.write('{"seed": 2, "ru')  # a line cut off by the kill
        monkeypatch.setattr(PushLine, "reset", killed_at(None))
        resets.clear()
        resumed = run(out, workers)
        if workers == 1:  # (a worker's resets are in its own process)
            assert resets == [0, 1001, 2000, 2001], "the animated episode and the three not done, nothing else"
        for key in ("episodes_detail", "per_seed", "successes", "failures", "animations"):
            assert resumed[key] == whole[key], key
        assert not (out / "episodes.jsonl").exists()
    # another evaluation's journal: refused, not mixed in
    monkeypatch.setattr(PushLine, "reset", killed_at(1001))
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "other")
    monkeypatch.setattr(PushLine, "reset", reset)
    refused = r"other/episodes.jsonl: an unfinished evaluation of something else \(protocol"
    with pytest.raises(ConfigError, match=refused):
        run(tmp_path / "other", config=cfg.model_copy(update={"max_steps": 13}))
    torch = pytest.importorskip("torch")
    retrained = registry.build("policy", "push-forward")
    with torch.no_grad():
        for p in retrained.parameters():
            p.add_(1.0)
    checkpoint.save(retrained, tmp_path / "policy")
    with pytest.raises(ConfigError, match=r"\(policy differ\); delete it to start over, or give another --out"):
        run(tmp_path / "other")


def test_an_evaluation_journal_survives_its_own_output_a_failed_start_and_refuses_other_code(tmp_path, monkeypatch):
    """The journal's identity hashes only the files a model is loaded from, so the default output inside a model
    folder (POLICY/eval/...) does not change it; a journal with no episode yet (a start-up that failed, a kill while
    its first line was written) is started again; one written by other code is refused; a crashed worker's episode
    is not journalled (a resume runs it again)."""
    from closed_loop_plugins import PushLine

    from cogrobot import checkpoint
    from cogrobot.control.closed_loop import Rollout
    from cogrobot.control.journal import EpisodeJournal, identity
    from cogrobot.control.trained import evaluate_trained
    from cogrobot.core.errors import ConfigError
    from cogrobot.io import read_jsonl

    registry = _registry()
    checkpoint.save(registry.build("policy", "push-forward"), tmp_path / "policy")
    cfg = ClosedLoopConfig(seeds=2, runs=2, max_steps=12, animations=0, first_env_seed=0)

    def run(out=None):  # out None: the default, inside the model folder
        return evaluate_trained(registry, "push-line", {}, tmp_path / "policy", None, cfg, out, progress=False)

    reset = PushLine.reset

    def fake(self, seed):
        if seed == 1000:
            raise KeyboardInterrupt
        return reset(self, seed)

    monkeypatch.setattr(PushLine, "reset", fake)
    with pytest.raises(KeyboardInterrupt):
        run()
    journals = list((tmp_path / "policy").rglob("episodes.jsonl"))
    assert len(journals) == 1 and len(read_jsonl(journals[0])[0]) == 3, "the identity and two episodes"
    monkeypatch.setattr(PushLine, "reset", reset)
    summary, out = run()
    assert summary["episodes"] == 4 and not journals[0].exists(), "resumed, not refused for its own output"
    whole = summary["episodes_detail"]

    # a journal that holds only its first line, or a cut-off one: started again, whatever it says
    for text in ('{"journal": 1, "spec": {"sim_name": "elsewhere"}}\n', '{"journal": 1, "sp'):
        (out / "episodes.jsonl").write_text(text)
        assert run(out)[0]["episodes_detail"] == whole
    # other code: refused by name (the identity's commit, what environment() records)
    import cogrobot.rundir

    environment = cogrobot.rundir.environment
    monkeypatch.setattr(cogrobot.rundir, "environment", lambda: {**environment(), "git_commit": "1" * 40})
    ident = identity(*_journal_spec(tmp_path / "policy", cfg))
    assert ident["commit"] == "1" * 40, "the commit environment() records"
    journal = EpisodeJournal(tmp_path / "code", {**ident, "commit": "0" * 40})
    journal.resume(cfg)
    journal.append(Rollout(0, 0, 0, success=True, steps=3, reason="success"))
    journal.append(Rollout(0, 1, 1, reason="WorkerCrashed: killed by signal 9"))
    assert len(read_jsonl(journal.path)[0]) == 2, "the crashed one is not journalled"
    with pytest.raises(ConfigError, match=r"code/episodes.jsonl: an unfinished evaluation of something else \(commit"):
        EpisodeJournal(tmp_path / "code", ident).resume(cfg)


def _journal_spec(policy, cfg):
    from cogrobot.control.closed_loop import EvalSpec

    return EvalSpec("push-line", {}, str(policy), None), cfg
