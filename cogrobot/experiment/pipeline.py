"""``cogrobot run``: ordered stages over one run directory, each done once per input key.

A stage is done when its ``done.json`` holds the same input key: a hash of the stage's format
version, the config fields it reads, an optional fingerprint of its other inputs, and the keys of
the stages it depends on, so a change upstream redoes everything downstream, a second run of the
same config only reuses, and output made by code of an older format is recomputed, not loaded.

A *shared* stage (episodes, prepared data, the autoencoder, text-to-flow) writes its output to
``<output_dir>/cache/<stage>-<key>/`` instead, so every run whose inputs are the same (the variants
of an ablation) reuses it; the run's own ``stages/<name>/done.json`` points there.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from cogrobot.assembler import Assembler
from cogrobot.config import RunConfig
from cogrobot.io import write_json
from cogrobot.rundir import RunDir, stage_cache

#: Enters every stage key: raise it when what any stage writes changes meaning, so old outputs are redone.
FORMAT_VERSION = 2


@dataclass
class RunContext:
    """What a stage gets: the run's resolved config, its components, its directory and earlier results."""

    assembler: Assembler
    run: RunDir
    log: Callable[[str], None] = print
    results: dict[str, dict] = field(default_factory=dict)
    outputs: dict[str, Path] = field(default_factory=dict)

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


def stage_key(config: RunConfig, stage: Stage, upstream: str, fingerprint: str = "") -> str:
    text = f"v{FORMAT_VERSION}.{stage.version}|{upstream}|{stage.name}|{config.digest(*stage.reads)}|{fingerprint}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _reusable(record_file: Path, key: str) -> dict | None:
    """The done record in ``record_file`` when it has ``key`` and every output it lists still exists."""
    record = json.loads(record_file.read_text()) if record_file.is_file() else {}
    if record.get("key") != key:
        return None
    if not Path(record.get("path", record_file.parent)).is_dir():
        return None
    return record


def run_pipeline(
    config: RunConfig,
    run_dir: str | Path | None = None,
    *,
    registry,
    stages: list[Stage],
    force: bool = False,
    log: Callable[[str], None] = print,
) -> RunContext:
    """Resolve ``config``, prepare the run directory and run (or reuse) each enabled stage in order.

    ``cogrobot run``'s stages are :func:`cogrobot.experiment.stages.run_experiment`'s.
    """
    with Assembler(config, registry) as assembler:
        config = assembler.config
        run = RunDir(run_dir if run_dir else Path(config.output_dir) / config.name)
        run.open(config, force)
        ctx = RunContext(assembler, run, log)
        keys: dict[str, str] = {}
        previous = ""
        for stage in stages:
            if not stage.enabled(assembler):
                continue
            after = stage.after if stage.after is not None else ((previous,) if previous else ())
            fingerprint = stage.fingerprint(assembler) if stage.fingerprint else ""
            key = stage_key(config, stage, ",".join(keys[a] for a in after if a in keys), fingerprint)
            keys[stage.name], previous = key, stage.name
            done = run.done_file(stage.name)
            out = stage_cache(config.output_dir, stage.name, key) if stage.shared else done.parent
            ctx.outputs[stage.name] = out
            for record_file in (done, out / "done.json") if not force else ():
                record = _reusable(record_file, key)
                if record is not None:
                    ctx.results[stage.name] = record["result"]
                    if record_file != done:
                        write_json(done, {**record, "path": str(out)})
                    log(f"[{stage.name}] reused ({record['seconds']:.1f} s when it ran)")
                    break
            if stage.name in ctx.results:
                continue
            log(f"[{stage.name}] running")
            run.event(stage=stage.name, event="start")
            out.mkdir(parents=True, exist_ok=True)
            t0 = time.perf_counter()
            result = stage.run(ctx, out)
            seconds = time.perf_counter() - t0
            ctx.results[stage.name] = result
            record = {"key": key, "seconds": seconds, "result": result, "path": str(out)}
            if stage.shared:
                write_json(out / "done.json", record)
            write_json(done, record)
            run.event(stage=stage.name, event="done", seconds=round(seconds, 3))
            log(f"[{stage.name}] done in {seconds:.1f} s")
    return ctx
