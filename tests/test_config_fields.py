"""Every field of the run config's own sections, against the list committed beside this test.

A field added to a section changes the digest of every config (the run directory's, the stages' keys), so every
finished run and cache made before it would be redone or refused. The list makes the change visible: add the new
field to tests/data/run_config_fields.txt, and to ``ADDED_FIELDS`` in cogrobot/config/run.py with the value that
behaves as before it existed (when one does), so that old runs keep their digests.
"""

from pathlib import Path

from pydantic import BaseModel

from cogrobot.config import RunConfig
from cogrobot.config.run import ADDED_FIELDS

LISTED = Path(__file__).parent / "data" / "run_config_fields.txt"
SECTIONS = ("episodes", "data", "train", "sampling", "eval")  # plugins' params: registry.yaml records those


def _fields(model: type[BaseModel], prefix: str) -> list[str]:
    out = []
    for name, info in model.model_fields.items():
        sub = info.annotation if isinstance(info.annotation, type) and issubclass(info.annotation, BaseModel) else None
        out += _fields(sub, f"{prefix}{name}.") if sub is not None else [f"{prefix}{name}"]
    return out


def current_fields() -> list[str]:
    models = {s: RunConfig.model_fields[s].annotation for s in SECTIONS}
    return sorted(f for s, m in models.items() for f in _fields(m, f"{s}."))


def test_the_run_config_fields_are_the_listed_ones():
    listed = [line for line in LISTED.read_text().splitlines() if line and not line.startswith("#")]
    now = current_fields()
    added, gone = sorted(set(now) - set(listed)), sorted(set(listed) - set(now))
    assert not added and not gone, (
        f"run config fields changed (added {added}, gone {gone}): update {LISTED.name}; for each added field whose "
        "some value behaves as before it, add that value to ADDED_FIELDS in cogrobot/config/run.py, or every "
        "finished run and cache made before it is redone"
    )
    assert set(ADDED_FIELDS) <= set(now), "an ADDED_FIELDS entry names no field"
