"""The run config: one pydantic ``RunConfig`` with a component spec per slot and one section per stage.

In YAML a slot is ``generator: {type: dit-small, depth: 4}``: ``type`` names the plugin, every
other key is a field of that plugin's ``Config``. The CLI only fills fields: ``--generator X``
sets a slot's type (dropping params meant for the previous type) and ``--set a.b=v`` any field,
its value parsed as YAML (``--set train.lr=1e-4``, ``--set generator.depth=4``).
"""

from __future__ import annotations

import hashlib
import json
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_serializer, model_validator

from cogrobot.config.data import DataConfig, EpisodesConfig
from cogrobot.config.evaluation import EvalConfig, SamplingConfig
from cogrobot.config.files import apply_sets, parse_set, read_yaml
from cogrobot.config.train import TrainConfig
from cogrobot.core import INTERFACES
from cogrobot.core.errors import ConfigError, choices

#: Component slots of a run, each holding a plugin of the kind with the same name.
SLOTS = tuple(INTERFACES)

#: Fields added to the config after runs were made with it, each with the value that behaves as before the field
#: existed. Holding that value, a field is left out of every digest (the run directory's config digest, the
#: stages' keys, the trainings' fingerprints), so a run or cache made before the field stays itself and is reused
#: rather than recomputed; any other value is a new config. Add an entry with every such field (a field whose
#: old behaviour no value reproduces needs none: its runs are then redone, as they must be). Runs made after a
#: field came and before its entry hashed it in: :func:`raw_digests` gives their digests, which a run directory
#: and the stages' records are also matched against (cogrobot.rundir.RunDir.check, cogrobot.experiment.pipeline).
#: Entries are ``section.field`` (two parts). tests/test_config_fields.py fails when a section gains a field, to
#: say so here.
ADDED_FIELDS: dict[str, Any] = {
    "train.export": "best",  # 4747def: before it, a training that scored held-out data exported its best weights
}
assert all(path.count(".") == 1 for path in ADDED_FIELDS), "ADDED_FIELDS entries are section.field"
_RAW = {"on": False}


@contextmanager
def raw_digests():
    """Within the block every digest hashes the config as it is, added fields included: the digests of runs
    made between a field's arrival and its :data:`ADDED_FIELDS` entry."""
    saved, _RAW["on"] = _RAW["on"], True
    try:
        yield
    finally:
        _RAW["on"] = saved


def without_added(data: dict, section: str = "") -> dict:
    """``data`` (a config dump, or the ``section`` of one, e.g. ``train``) without the :data:`ADDED_FIELDS` that
    hold their old behaviour's value: what a digest hashes (unchanged inside :func:`raw_digests`)."""
    if _RAW["on"]:
        return dict(data)
    out = dict(data)
    for path, old in ADDED_FIELDS.items():
        head, _, key = path.rpartition(".")
        if section:
            if head != section:
                continue
            if out.get(key) == old:
                del out[key]
        elif isinstance(out.get(head), dict) and out[head].get(key) == old:
            out[head] = {k: v for k, v in out[head].items() if k != key}
    return out


DEFAULT_CONFIG = Path(__file__).parent / "default.yaml"  # the demo run
BARE_CONFIG = Path(__file__).parent / "bare.yaml"  # nothing set: every field at its code default


class ComponentSpec(BaseModel):
    """A plugin ``type`` and the params for its Config (flat in YAML, beside ``type``)."""

    model_config = ConfigDict(extra="forbid")
    type: str = Field(description="Registered plugin name.")
    params: dict[str, Any] = Field(default_factory=dict, description="Fields of the plugin's Config.")

    @model_validator(mode="before")
    @classmethod
    def _flat(cls, data: Any) -> Any:
        if isinstance(data, str):
            return {"type": data}
        if isinstance(data, dict) and "params" not in data:
            data = dict(data)
            if "type" not in data:
                raise ValueError("a component needs a 'type'")
            return {"type": data.pop("type"), "params": data}
        return data

    @model_serializer
    def _dump(self) -> dict[str, Any]:
        return {"type": self.type, **self.params}


class RunConfig(BaseModel):
    """Everything one run needs. Components left null are not used by this run."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field("run", description="Run name; the run directory is <output_dir>/<name>.")
    output_dir: str = Field("runs", description="Folder that holds run directories.")
    seed: int = Field(0, description="Global seed for data splits, initialisation and sampling.")
    flow: ComponentSpec | None = Field(None, description="FlowEstimator for ground-truth flow.")
    text_encoder: ComponentSpec | None = Field(None, description="TextEncoder for instructions.")
    conditioner: ComponentSpec | None = Field(None, description="FlowConditioner; 'none' is the SFT baseline.")
    generator: ComponentSpec | None = Field(None, description="VideoGenerator backbone.")
    policy: ComponentSpec | None = Field(None, description="GoalPolicy.")
    embodiment: ComponentSpec | None = Field(None, description="Embodiment of the robot.")
    simulator: ComponentSpec | None = Field(None, description="Simulator backend and task.")
    episodes: EpisodesConfig = Field(default_factory=EpisodesConfig, description="Where the episodes come from.")
    sampling: SamplingConfig = Field(default_factory=SamplingConfig, description="Validation sampling.")
    eval: EvalConfig = Field(default_factory=EvalConfig, description="Video metrics: weights files, scored frames.")
    data: DataConfig = Field(default_factory=DataConfig, description="Clips, flow videos and prepare settings.")
    train: TrainConfig = Field(default_factory=TrainConfig, description="Optimiser, schedule, logs, checkpoints.")

    def slots(self) -> dict[str, ComponentSpec]:
        return {s: getattr(self, s) for s in SLOTS if getattr(self, s) is not None}

    def digest(self, *fields: str) -> str:
        """Short content hash of the whole config, or of the named top-level fields."""
        data = without_added(self.model_dump(mode="json"))
        if fields:
            data = {f: data[f] for f in fields}
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]

    def digests(self) -> tuple[str, ...]:
        """Every digest this config may have been recorded under: :meth:`digest`, and its digest inside
        :func:`raw_digests` (a run made while an added field was still hashed)."""
        with raw_digests():
            raw = self.digest()
        return tuple(dict.fromkeys((self.digest(), raw)))

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


def _section_model(field: str) -> type[BaseModel] | None:
    """The pydantic model of a config section (``data``, ``train``, ...), None for slots and scalars."""
    info = RunConfig.model_fields.get(field)
    if info is None:
        return None
    for candidate in (info.annotation, *getattr(info.annotation, "__args__", ())):
        if isinstance(candidate, type) and issubclass(candidate, BaseModel) and candidate is not ComponentSpec:
            return candidate
    return None


def _validate(data: dict[str, Any], source: str, sets: list[str] = ()) -> RunConfig:
    """``data`` as a RunConfig; an error names ``source``, or the ``--set`` whose key it is about."""
    try:
        return RunConfig.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = [str(p) for p in err["loc"]]
        for item in sets:
            parts = parse_set(item)[0]
            if parts[: len(loc)] == loc[: len(parts)]:
                source = f"--set {item}"
        if err["type"] == "extra_forbidden":
            owner = RunConfig if len(loc) == 1 else _section_model(loc[0])
            if owner is not None and len(loc) <= 2:
                where = "config" if len(loc) == 1 else f"section '{loc[0]}'"
                raise ConfigError(
                    f"{source}: {where} has no field '{loc[-1]}'; valid fields: {choices(owner.model_fields)}"
                ) from None
        more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
        raise ConfigError(f"{source}: field '{'.'.join(loc)}': {err['msg']}{more}") from None


def apply_overrides(data: dict[str, Any], types: dict[str, str] | None = None, sets: list[str] = ()) -> dict[str, Any]:
    """Return ``data`` with slot types replaced (``--generator NAME``) and ``--set KEY.PATH=VALUE`` applied.

    A slot given as a bare name (``flow: dis``) is expanded to ``{type: dis}`` before a ``--set`` reaches
    into it; a ``--set`` into a slot that is not set at all asks for its type first.
    """
    data = dict(data)
    for slot, type_name in (types or {}).items():
        if type_name is None:
            continue
        old = data.get(slot)
        old_type = old.get("type") if isinstance(old, dict) else old
        data[slot] = {"type": type_name} if old_type != type_name or not isinstance(old, dict) else old
    for item in sets:
        parts, _ = parse_set(item)
        slot = parts[0]
        if len(parts) > 1 and slot in SLOTS:
            if isinstance(data.get(slot), str):
                data[slot] = {"type": data[slot]}
            elif data.get(slot) is None:
                raise ConfigError(
                    f"--set {item.split('=', 1)[0]}: slot '{slot}' is not set; "
                    f"give its type first (--{slot.replace('_', '-')} NAME)"
                )
    return apply_sets(data, sets)


def load_config(path: str | Path | None = None, types: dict[str, str] | None = None, sets: list[str] = ()) -> RunConfig:
    """Read ``path`` (the embedded default when None), apply CLI overrides and validate."""
    src = Path(path) if path else DEFAULT_CONFIG
    data = apply_overrides(read_yaml(src), types, sets)
    return _validate(data, str(src), sets)


def with_sets(config: RunConfig, sets: list[str], sections: tuple[str, ...] | None = None) -> RunConfig:
    """``config`` with the ``--set KEY.PATH=VALUE`` overrides of ``sets`` applied and validated as
    :func:`load_config` does; ``sections``: the only top-level keys they may name (e.g. ``("sampling",)`` for a
    command that samples trained models, where any other field would change nothing)."""
    for item in sets:
        head = parse_set(item)[0][0]
        if sections is not None and head not in sections:
            fields = choices(f"{sec}.{f}" for sec in sections for f in _section_model(sec).model_fields)
            raise ConfigError(f"--set {item}: only these fields apply here: {fields}")
    return _validate(apply_sets(config.model_dump(mode="json"), sets), "--set", sets)


def resolve(config: RunConfig, registry) -> RunConfig:
    """Validate every slot against its plugin's Config and fill in all defaults (idempotent)."""
    updates = {}
    for slot, spec in config.slots().items():
        cls = registry.get(slot, spec.type)
        params = cls.parse_config(spec.params).model_dump(mode="json")
        updates[slot] = ComponentSpec(type=spec.type, params=params)
    return config.model_copy(update=updates)


__all__ = ["SLOTS", "ComponentSpec", "RunConfig", "apply_overrides", "load_config", "resolve", "with_sets"]
