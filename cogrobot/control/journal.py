"""A closed-loop evaluation's episode journal, so that a killed ``cogrobot eval`` resumes where it stopped.

``OUT/episodes.jsonl``: its first line says what is evaluated (the :class:`~cogrobot.control.closed_loop.EvalSpec`,
the protocol, the torch threads per episode, digests of the policy's and the planner's model files, the code's
commit), every other line one finished episode (its ``episodes_detail`` entry, per-stage seconds,
``compile_failed``), fsynced as it ends. An episode's actions are a function of its seed alone (the same torch
threads, one compile mode for the whole evaluation), so a resumed evaluation gives the eval.json an uninterrupted one
gives, but for its timings (``seconds_per_step`` sums two processes' episodes) and ``workers`` (the resuming
command's). The episodes that record animations are run again (the journal keeps no frames), and so are those whose
worker process crashed (a crash is not a function of the seed). A journal of anything else (other weights, settings
or code) is refused with a one-line error, never mixed in; one that holds no episode yet (a start-up that failed, or
a kill while its first line was written) is started again; it is removed once eval.json is written.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from cogrobot.config.evaluation import ClosedLoopConfig
from cogrobot.control.closed_loop import EvalSpec, Rollout, episode_list
from cogrobot.control.parallel import CRASHED
from cogrobot.core.errors import ConfigError
from cogrobot.data.hashing import hash_files
from cogrobot.io import append_jsonl, read_jsonl, write_text

NAME = "episodes.jsonl"
# the trained parts a video planner run can hold (cogrobot.rundir.find_model's tasks)
PLANNER_TASKS = ("text-to-flow", "flow-to-video", "sft", "autoencoder")
# an episode line's fields (a Rollout's, but its frames and plans)
FIELDS = ("seed", "run", "env_seed", "success", "steps", "reason", "actions_sha1", "seconds", "compile_failed")


def model_digest(folder: Path) -> str:
    """The digest of the files a saved model is loaded from (config.json and model.safetensors): not of anything
    else in its folder, where an evaluation's default output lies."""
    return hash_files([folder / "config.json", folder / "model.safetensors"], "xxh3_128")


def identity(spec: EvalSpec, cfg: ClosedLoopConfig, threads: int = 1) -> dict:
    """What an episode's outcome depends on, as JSON values: the journal's first line."""
    from cogrobot.rundir import environment, find_model

    planner = None
    if spec.planner_spec not in (None, "", "none", "oracle"):
        models = {}
        for task in PLANNER_TASKS:
            try:
                models[task] = model_digest(find_model(Path(spec.planner_spec), task))
            except ConfigError:
                continue
        config = Path(spec.planner_spec) / "config.yaml"  # its sampling section is how the planner samples
        planner = {"models": models, "config": hash_files([config], "xxh3_128") if config.is_file() else None}
    record = {
        "journal": 1,
        "spec": asdict(spec),
        "protocol": cfg.model_dump(),
        "threads": threads,
        "policy": model_digest(find_model(Path(spec.policy_path), "policy")),
        "planner": planner,
        "commit": environment()["git_commit"],
    }
    return json.loads(json.dumps(record, default=str))  # tuples as lists: as read back


class EpisodeJournal:
    """``OUT/episodes.jsonl`` of one evaluation (see the module docstring)."""

    def __init__(self, out_dir: str | Path, ident: dict):
        self.path = Path(out_dir) / NAME
        self.ident = ident

    def resume(self, cfg: ClosedLoopConfig) -> dict[int, Rollout]:
        """The episodes (by protocol index) a killed evaluation of the same identity finished, except those that
        record animations; {} when there is no journal, which is then started. ConfigError for another's."""
        records = read_jsonl(self.path)[0] if self.path.is_file() else []  # a line cut off by the kill is skipped
        if not records or (len(records) == 1 and records[0].get("journal") is not None):
            # none, or nothing done yet (a start-up that failed, a kill while the first line was written): start
            self.path.parent.mkdir(parents=True, exist_ok=True)
            write_text(self.path, json.dumps(self.ident, default=str) + "\n")
            return {}
        head = records[0]
        if head.get("journal") is None:
            raise ConfigError(
                f"{self.path}: not an episode journal of 'cogrobot eval'; delete it or give another --out"
            )
        if head != self.ident:
            differ = sorted(
                k for k in set(head) | set(self.ident) if head.get(k) != self.ident.get(k) and k != "spec"
            ) + sorted(f"spec.{k}" for k in self.ident["spec"] if head.get("spec", {}).get(k) != self.ident["spec"][k])
            raise ConfigError(
                f"{self.path}: an unfinished evaluation of something else ({', '.join(differ)} differ); delete it to "
                "start over, or give another --out"
            )
        index = {(seed, run): i for i, (seed, run) in enumerate(episode_list(cfg))}
        done = {}
        for line, r in enumerate(records[1:], 2):
            missing = [k for k in FIELDS if k not in r]
            if missing:
                raise ConfigError(
                    f"{self.path}: line {line} lacks {', '.join(missing)} (another version's journal); delete it to "
                    "start over"
                )
            i = index.get((r["seed"], r["run"]))
            if i is not None and i >= cfg.animations:
                done[i] = Rollout(**{k: r[k] for k in FIELDS})
        return done

    def append(self, r: Rollout) -> None:
        """Journal a finished episode, unless its worker crashed (run again on a resume)."""
        if not r.reason.startswith(CRASHED):
            append_jsonl(self.path, {k: getattr(r, k) for k in FIELDS}, sync=True)

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


__all__ = ["NAME", "EpisodeJournal", "identity", "model_digest"]
