"""A closed-loop evaluation's episode journal, so that a killed ``cogrobot eval`` resumes where it stopped.

``OUT/episodes.jsonl``: its first line says what is evaluated (the :class:`~cogrobot.control.closed_loop.EvalSpec`,
the protocol, digests of the policy's and the planner's weights files, the code's commit), every other line one
finished episode (its ``episodes_detail`` entry, per-stage seconds, ``compile_failed``), fsynced as it ends. An
episode's actions are a function of its seed alone (one torch thread, one compile mode for the whole evaluation), so
a resumed evaluation gives the eval.json an uninterrupted one gives. The episodes that record animations are run
again (the journal keeps no frames). A journal of anything else (other weights, settings or code) is refused with a
one-line error, never mixed in; it is removed once eval.json is written.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

from cogrobot.config.evaluation import ClosedLoopConfig
from cogrobot.control.closed_loop import EvalSpec, Rollout, episode_list
from cogrobot.core.errors import ConfigError
from cogrobot.io import append_jsonl, read_jsonl

NAME = "episodes.jsonl"
# the trained parts a video planner run can hold (cogrobot.rundir.find_model's tasks)
PLANNER_TASKS = ("text-to-flow", "flow-to-video", "sft", "autoencoder")


def files_digest(folders: list[Path]) -> str:
    """SHA-1 over the names and bytes of the files in ``folders`` (a model's config.json and weights)."""
    h = hashlib.sha1()
    for folder in folders:
        for f in sorted(p for p in folder.rglob("*") if p.is_file()):
            h.update(f"{f.relative_to(folder)}:".encode())
            with open(f, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
    return h.hexdigest()


def identity(spec: EvalSpec, cfg: ClosedLoopConfig) -> dict:
    """What an episode's outcome depends on, as JSON values: the journal's first line."""
    from cogrobot.rundir import environment, find_model

    planner = None
    if spec.planner_spec not in (None, "", "none", "oracle"):
        folders = []
        for task in PLANNER_TASKS:
            try:
                folders.append(find_model(Path(spec.planner_spec), task))
            except ConfigError:
                continue
        config = Path(spec.planner_spec) / "config.yaml"  # its sampling section is how the planner samples
        planner = files_digest(folders) + (
            ":" + hashlib.sha1(config.read_bytes()).hexdigest() if config.is_file() else ""
        )
    record = {
        "journal": 1,
        "spec": asdict(spec),
        "protocol": cfg.model_dump(),
        "policy": files_digest([find_model(Path(spec.policy_path), "policy")]),
        "planner": planner,
        "commit": environment().get("commit"),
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
        if not self.path.is_file():
            self.path.parent.mkdir(parents=True, exist_ok=True)
            append_jsonl(self.path, self.ident, sync=True)
            return {}
        records, _ = read_jsonl(self.path)  # a line cut off by the kill is skipped
        head = records[0] if records else {}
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
        for r in records[1:]:
            i = index.get((r.get("seed"), r.get("run")))
            if i is not None and i >= cfg.animations:
                done[i] = Rollout(
                    r["seed"], r["run"], r["env_seed"], r["success"], r["steps"], r["reason"],
                    seconds=r["seconds"], actions_sha1=r["actions_sha1"], compile_failed=r["compile_failed"],
                )  # fmt: skip
        return done

    def append(self, r: Rollout) -> None:
        keys = ("seed", "run", "env_seed", "success", "steps", "reason", "actions_sha1", "seconds", "compile_failed")
        append_jsonl(self.path, {k: getattr(r, k) for k in keys}, sync=True)

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


__all__ = ["NAME", "EpisodeJournal", "files_digest", "identity"]
