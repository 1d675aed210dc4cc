"""``cogrobot run``: ordered stages over one run directory, each done once per input key.

A stage is done when its ``done.json`` holds the same input key: a hash of the stage's format
version, the config fields it reads, an optional fingerprint of its other inputs, and the keys of
the stages it depends on, so a change upstream redoes everything downstream, a second run of the
same config only reuses, and output made by code of an older format is recomputed, not loaded.

A *shared* stage (episodes, prepared data, the autoencoder, text-to-flow) writes its output to
``<output_dir>/cache/<stage>-<key>/`` instead, so every run whose inputs are the same (the variants
of an ablation) reuses it; the run's own ``stages/<name>/done.json`` points there. One process at a time
makes a shared stage (the lock file ``cache/<stage>-<key>.lock``): another run needing it meanwhile waits, then
reuses it (``cogrobot ablate --shard``).

A done record also lists the files the stage made (its ``outputs``: each file's size, and the
XXH3-128 digest of files up to :data:`DIGEST_LIMIT`). A stage is reused only while every one of
them is still there and unchanged; otherwise the log says which file is missing or changed and the
stage is recomputed, and so is every stage after it (their inputs were remade). A training's
checkpoints and cached latents (:data:`UNCHECKED_DIRS`) are neither listed nor checked: they are
resume state and a cache, not what a later stage reads, and deleting them frees disk without
costing the stage.

A record names the folder it was made in (``path``). Reused from another place (the project
moved, or a worktree whose ``runs/`` was a link to this one), its paths under that folder, and
under the run it belonged to, are read where they are now (:func:`moved_record`).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable
from contextlib import ExitStack, nullcontext
from dataclasses import dataclass, field
from pathlib import Path

from cogrobot.assembler import Assembler
from cogrobot.config import RunConfig
from cogrobot.config.run import raw_digests
from cogrobot.data.hashing import hash_files
from cogrobot.io import exclusive, write_json
from cogrobot.rundir import RunDir, stage_cache

#: Enters every stage key: raise it when what any stage writes changes meaning, so old outputs are redone.
FORMAT_VERSION = 2

#: Outputs up to this size have their digest recorded and checked on reuse; larger ones their size.
DIGEST_LIMIT = 64 << 20

#: Folders of a training (``train/<task>/<folder>``, cogrobot.rundir.TrainDir) that are not its result, so neither
#: recorded nor checked on reuse: its checkpoints (resume state; ``keep_last`` prunes them, and the result is its
#: exported ``model/``) and the latents cached beside an autoencoder (encoded again when missing).
UNCHECKED_DIRS = ("checkpoints", "latents")


def _is_unchecked(parts: tuple[str, ...]) -> bool:
    """Whether a path (its parts, below a run or stage folder) lies in a training's :data:`UNCHECKED_DIRS`."""
    return any(
        (p in UNCHECKED_DIRS and i >= 2 and parts[i - 2] == "train")
        or (p == "latents" and i >= 1 and parts[i - 1] == "train")
        for i, p in enumerate(parts)
    )  # train/<task>/checkpoints, train/<task>/latents, and a run's own train/latents (RunDir.latent_cache)


@dataclass
class RunContext:
    """What a stage gets: the run's resolved config, its components, its directory and earlier results."""

    assembler: Assembler
    run: RunDir
    log: Callable[[str], None] = print
    results: dict[str, dict] = field(default_factory=dict)
    outputs: dict[str, Path] = field(default_factory=dict)
    #: Whether the stage now running runs because a stage before it ran (or ``--force``): a training then starts
    #: over instead of resuming the checkpoints it made from the old inputs (a killed run resumes).
    restart: bool = False
    #: With ``run_pipeline(plan=True)``: stage name -> "reused" or "run", what a run would do.
    plan: dict[str, str] = field(default_factory=dict)

    @property
    def config(self) -> RunConfig:
        return self.assembler.config

    @property
    def registry(self):
        return self.assembler.registry


@dataclass
class Stage:
    """One step of a run. ``reads`` names the top-level config fields whose change redoes it."""

    name: str
    run: Callable[[RunContext, Path], dict]  # (context, output folder) -> JSON-able result
    reads: tuple[str, ...]
    enabled: Callable[[Assembler], bool] = lambda assembler: True
    shared: bool = False
    #: Stages whose keys enter this one's (None: the previous enabled stage); disabled ones are skipped.
    after: tuple[str, ...] | None = None
    #: Extra input identity beyond the config, e.g. the files of an input folder.
    fingerprint: Callable[[Assembler], str] | None = None
    #: Raise when this stage's output changes format (its old outputs are then recomputed).
    version: int = 1
    #: The files and folders it makes, checked before reuse (None: its output folder).
    outputs: Callable[[RunContext, Path], list[Path]] | None = None
    #: The training steps it runs (a training's configured ``train.steps``), for the run's time estimate.
    steps: Callable[[Assembler], int] | None = None

    def output_paths(self, ctx: RunContext, out: Path) -> list[Path]:
        return self.outputs(ctx, out) if self.outputs is not None else [out]


def stage_key(config: RunConfig, stage: Stage, upstream: str, fingerprint: str = "") -> str:
    text = f"v{FORMAT_VERSION}.{stage.version}|{upstream}|{stage.name}|{config.digest(*stage.reads)}|{fingerprint}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _name(path: Path, root: Path) -> str:
    """How a done record names an output: relative to the run directory inside it (a copied run
    checks its own files), else absolute."""
    path = Path(os.path.abspath(path))
    try:
        return str(path.relative_to(os.path.abspath(root)))
    except ValueError:
        return str(path)


def _files(paths: list[Path]) -> list[Path]:
    """The files of ``paths`` (folders walked, links to folders inside them not followed, and the
    :data:`UNCHECKED_DIRS` inside them left out)."""
    found = []
    for p in paths:
        if p.is_file():
            found.append(p)
        elif p.is_dir():
            for folder, dirs, names in os.walk(p):
                below = Path(folder).relative_to(p).parts
                dirs[:] = sorted(d for d in dirs if not _is_unchecked((p.parent.name, p.name, *below, d)))
                found += [Path(folder) / n for n in sorted(names) if (Path(folder) / n).is_file()]
    return found


def _unchecked(name: str, made_in: str) -> bool:
    """Whether a recorded output lies in one of the :data:`UNCHECKED_DIRS` (records written before they were
    left out list them): judged below the run or the stage folder, never by the folders above them."""
    path = Path(name)
    if path.is_absolute():
        try:
            path = path.relative_to(made_in)
        except ValueError:
            return False
    return not path.is_absolute() and _is_unchecked(path.parts)


def inventory(paths: list[Path], root: Path, skip: tuple[Path, ...] = ()) -> dict[str, dict]:
    """``{name: {"size": n, "digest": ...}}`` of every file in ``paths`` (digest up to DIGEST_LIMIT)."""
    out = {}
    skipped = {os.path.abspath(p) for p in skip}
    for f in _files(paths):
        if os.path.abspath(f) in skipped:
            continue
        entry = {"size": f.stat().st_size}
        if entry["size"] <= DIGEST_LIMIT:
            entry["digest"] = hash_files([f], "xxh3_128")
        out[_name(f, root)] = entry
    return out


def output_problem(record: dict, root: Path, declared: list[Path]) -> str | None:
    """What is wrong with a done record's outputs (None when all are there and unchanged)."""
    outputs = record.get("outputs")
    if outputs is None:  # a record written before outputs were listed: its folders must still be there
        gone = [p for p in declared if not p.exists()]
        return f"{gone[0]} is missing" if gone else None
    made_in = made_in_folder(record)
    for name, entry in outputs.items():
        if _unchecked(name, made_in):
            continue
        path = root / name if not Path(name).is_absolute() else Path(name)
        if not path.is_file():
            return f"{path} is missing"
        if path.stat().st_size != entry["size"]:
            return f"{path} changed since it was made ({path.stat().st_size} bytes, not {entry['size']})"
        if "digest" in entry and hash_files([path], "xxh3_128") != entry["digest"]:
            return f"{path} changed since it was made (its digest differs)"
    return None


def duration(seconds: float) -> str:
    """``42 s``, ``7 min``, ``1 h 20 min``: a time for a person to read."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds // 3600:.0f} h {seconds % 3600 / 60:.0f} min"


class Progress:
    """Which stage of how many a run is on, its elapsed time, and the training time left at the measured rate.

    The estimate counts the training steps of the stages still to come (:attr:`Stage.steps`) at the
    seconds per step of the latest training timed on this run (the autoencoder's steps are far cheaper
    than a generator's: pooling them would underestimate the generators); it says nothing until one has
    been timed, and leaves out the stages that train nothing (evaluation takes minutes of its own on a
    big run).
    """

    def __init__(self, stages: list[Stage], assembler: Assembler, log: Callable[[str], None]):
        self.names = [s.name for s in stages]
        self.steps = {s.name: s.steps(assembler) if s.steps else 0 for s in stages}
        self.log, self.t0 = log, time.perf_counter()
        self.rate: float | None = None  # seconds per step of the latest timed training

    def start(self, name: str) -> None:
        self.log(f"stage {self.names.index(name) + 1}/{len(self.names)}: {name}")

    def done(self, name: str, seconds: float, result: dict) -> str:
        """What to add to the stage's 'done' line: the run's elapsed time and the estimate."""
        steps = int(result.get("steps_this_run", self.steps[name])) if self.steps[name] else 0  # fewer after a resume
        if steps:
            self.rate = seconds / steps
        text = f"{duration(time.perf_counter() - self.t0)} since the run began"
        left = sum(self.steps[n] for n in self.names[self.names.index(name) + 1 :])
        if left and self.rate is not None:
            rate = self.rate
            text += f"; about {duration(rate * left)} of training left at the measured {rate:.2g} s/step ({left} steps)"
        return text


def made_in_folder(record: dict) -> str:
    """The absolute folder a done record was made in: its ``path``; a relative one (records before session 14,
    relative to where the run was started) read off its absolute output names (``<there>/<path>/...``), else
    taken from here."""
    relative = os.path.normpath(record.get("path") or ".")
    if os.path.isabs(relative):
        return relative
    part = os.sep + relative.strip(os.sep) + os.sep
    for name in record.get("outputs") or {}:
        i = name.find(part) if os.path.isabs(name) else -1
        if i >= 0:
            return name[: i + len(part) - 1]
    return os.path.abspath(relative)


def moved_record(record: dict, out: Path, run_root: Path | None = None) -> dict:
    """``record`` with every path under the folder it was made in (its ``path``) moved to ``out``, where that
    stage's output is now, and, for a run's own stage (``run_root``: its folder was ``<run>/stages/<name>``),
    every path under the run it was made in moved to ``run_root``. Unchanged when nothing moved."""
    if not record.get("path"):
        return record
    moves = [(made_in_folder(record), os.path.abspath(out))]
    if run_root is not None:
        moves.append((os.path.dirname(os.path.dirname(moves[0][0])), os.path.abspath(run_root)))
    moves = [(old, new) for old, new in moves if old != new]
    if not moves:
        return record

    def move(value):
        if isinstance(value, str):
            for old, new in moves:
                if value == old or value.startswith(old + os.sep):
                    return new + value[len(old) :]
            return value
        if isinstance(value, dict):
            return {move(k): move(v) for k, v in value.items()}
        if isinstance(value, list):
            return [move(v) for v in value]
        return value

    return move(record)


def _reusable(record_file: Path, key: str) -> dict | None:
    """The done record in ``record_file`` when it has ``key``."""
    try:
        record = json.loads(record_file.read_text()) if record_file.is_file() else {}
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None  # a damaged record: the stage is recomputed
    return record if record.get("key") == key else None


def run_pipeline(
    config: RunConfig,
    run_dir: str | Path | None = None,
    *,
    registry,
    stages: list[Stage],
    force: bool = False,
    plan: bool = False,
    planned: set[str] | None = None,
    log: Callable[[str], None] = print,
) -> RunContext:
    """Resolve ``config``, prepare the run directory and run (or reuse) each enabled stage in order.

    ``cogrobot run``'s stages are :func:`cogrobot.experiment.stages.run_experiment`'s. ``plan``: decide every
    stage as a run would (reused, or to run and why) and say so, writing and running nothing; the decisions are
    in ``ctx.plan`` (stage name -> ``"reused"`` or ``"run"``). ``planned``: the shared stages (``name-key``) earlier
    plans of the same job (an ablation's runs) would make: here they count as reused; this plan adds its own.
    """
    with Assembler(config, registry) as assembler, ExitStack() as held:
        config = assembler.config
        run = RunDir(run_dir if run_dir else Path(config.output_dir) / config.name)
        run.check(config, force)  # before anything is written
        if not plan:
            # one process runs a run at a time: another one (an unsharded `ablate` started while a shard still runs
            # this run) waits until it ends, then finds its stages done and reuses them
            held.enter_context(exclusive(run.lock_file, lambda: log(f"waiting for another process running {run.root}")))
            run.open(config, force)
        ctx = RunContext(assembler, run, log)
        keys: dict[str, str] = {}
        raw_keys: dict[str, str] = {}
        ran: set[str] = set()  # stages run (not reused) this time: the stages after them run too
        made: dict[str, int] = {}  # shared stages made this time -> their cache record's mtime (ns)
        previous = ""
        enabled = [stage for stage in stages if stage.enabled(assembler)]
        progress = Progress(enabled, assembler, log)
        for stage in enabled:
            progress.start(stage.name)
            after = stage.after if stage.after is not None else ((previous,) if previous else ())
            fingerprint = stage.fingerprint(assembler) if stage.fingerprint else ""
            key = stage_key(config, stage, ",".join(keys[a] for a in after if a in keys), fingerprint)
            with raw_digests():  # the key a run made while an added field was still hashed recorded
                raw_print = stage.fingerprint(assembler) if stage.fingerprint else ""
                raw_key = stage_key(config, stage, ",".join(raw_keys[a] for a in after if a in raw_keys), raw_print)
            keys[stage.name], raw_keys[stage.name], previous = key, raw_key, stage.name
            done = run.done_file(stage.name)

            def folder(k: str, stage=stage, done=done) -> Path:  # where the stage's output of key k lies
                return stage_cache(config.output_dir, stage.name, k) if stage.shared else done.parent

            out = ctx.outputs[stage.name] = folder(key)
            # a shared stage is made by one process at a time: a second run needing the same output (an ablation
            # shard, another run of the same output_dir) waits, then finds it made and reuses it
            lock = out.with_name(f"{out.name}.lock")
            wait = f"[{stage.name}] waiting for another run making it or checking it ({lock})"
            with exclusive(lock, lambda wait=wait: log(wait)) if stage.shared and not plan else nullcontext():
                upstream_ran = [a for a in after if a in ran]
                problems = []  # of the records tried, in order
                # the run's own record, then (a shared stage) the cache's: another run may have remade the cache since;
                # under this config's key, then under its raw key (:func:`cogrobot.config.run.raw_digests`)
                tries = []
                for k in dict.fromkeys((key, raw_key)) if not (force or upstream_ran) else ():
                    o = folder(k)
                    tries += [(done, k, o), (o / "done.json", k, o)] if stage.shared else [(done, k, o)]
                if not force and upstream_ran and stage.shared and all(a in made for a in upstream_ran):
                    # the upstream this run made is shared: another run (an ablation shard) that reused it may have
                    # made this stage from it since; its cache record, written after the upstream's, is reused
                    record_file = folder(key) / "done.json"
                    mtime = record_file.stat().st_mtime_ns if record_file.is_file() else 0
                    if mtime > max(made[a] for a in upstream_ran):
                        tries = [(record_file, key, folder(key))]
                for record_file, k, o in tries:
                    recorded = _reusable(record_file, k)
                    if recorded is None:
                        continue
                    out = ctx.outputs[stage.name] = o
                    record = moved_record(recorded, out, None if stage.shared else run.root)
                    problem = None if out.is_dir() else f"{out} is missing"
                    problem = problem or output_problem(record, run.root, stage.output_paths(ctx, out))
                    if problem:
                        problems.append(problem)
                        continue
                    ctx.results[stage.name] = record["result"]
                    if not plan and (
                        record_file != done or record is not recorded
                    ):  # the run's record, where it is now
                        write_json(done, {**record, "path": os.path.abspath(out)})
                    log(f"[{stage.name}] reused ({record['seconds']:.1f} s when it ran)")
                    break
                if stage.name in ctx.results:
                    if problems:  # this run's own record failed and the cache's passed: the cache changed after this
                        # run's later stages read it, so they are recomputed (the stage itself is not)
                        log(f"[{stage.name}] reused from the cache's record, changed since this run's ({problems[0]}): "
                            "the stages after it are recomputed")  # fmt: skip
                        ran.add(stage.name)
                    ctx.plan[stage.name] = "reused"
                    continue
                if problems:
                    log(f"[{stage.name}] not reused: {problems[-1]}")
                out = ctx.outputs[stage.name] = folder(key)  # a raw-key record tried above may have moved it
                if plan and planned is not None and stage.shared and f"{stage.name}-{key}" in planned:
                    log(f"[{stage.name}] reused (made by an earlier run of this job)")
                    ctx.plan[stage.name], ctx.results[stage.name] = "reused", {}
                    continue
                ran.add(stage.name)
                if plan:
                    if planned is not None and stage.shared:
                        planned.add(f"{stage.name}-{key}")
                    why = (
                        "forced"
                        if force
                        else f"after {', '.join(upstream_ran)}"
                        if upstream_ran
                        else "no record of its key"
                    )
                    log(f"[{stage.name}] would run ({why if not problems else 'its outputs changed'})")
                    ctx.plan[stage.name], ctx.results[stage.name] = "run", {}
                    continue
                log(f"[{stage.name}] running")
                run.event(stage=stage.name, event="start")
                out.mkdir(parents=True, exist_ok=True)
                for stale in (done, out / "done.json"):  # until it finishes again (a kill must not leave the old one)
                    stale.unlink(missing_ok=True)
                ctx.restart = force or bool(upstream_ran)
                t0 = time.perf_counter()
                result = stage.run(ctx, out)
                seconds = time.perf_counter() - t0
                ctx.results[stage.name] = result
                outputs = inventory(stage.output_paths(ctx, out), run.root, skip=(done, out / "done.json"))
                record = {
                    "key": key,
                    "seconds": seconds,
                    "result": result,
                    "path": os.path.abspath(out),
                    "outputs": outputs,
                }
                if stage.shared:
                    write_json(out / "done.json", record)
                    made[stage.name] = (out / "done.json").stat().st_mtime_ns
                write_json(done, record)
                run.event(stage=stage.name, event="done", seconds=round(seconds, 3))
                log(f"[{stage.name}] done in {seconds:.1f} s ({progress.done(stage.name, seconds, result)})")
    return ctx
