"""Config files and command-line assignments: the one YAML reader and the one ``--set`` parser.

Every YAML file a user hands cogrobot (run configs, teleop configs) is read by :func:`read_yaml`,
and every ``KEY=VALUE`` flag (``--set generator.depth=4``, ``cogrobot sim --set image_size=64``,
``cogrobot teleop replay --sim-set ...``) by :func:`parse_set` / :func:`apply_sets`, so a typo gives
the same one-line error everywhere, naming the file or the flag.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

from cogrobot.core.errors import ConfigError


def read_yaml(path: str | Path, what: str = "config file") -> dict[str, Any]:
    """The YAML mapping in ``path``; one-line errors for a missing file, bad syntax or a non-mapping.

    An empty file is an error too: a config that sets nothing is almost always the wrong file.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{what} '{path}' not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark else ""
        raise ConfigError(f"{path}: invalid YAML{where}: {getattr(exc, 'problem', exc)}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    if data is None:
        raise ConfigError(f"{path}: the file is empty; a {what} needs at least one field")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of fields, got {type(data).__name__}")
    return data


def parse_set(item: str, flag: str = "--set") -> tuple[list[str], Any]:
    """``"a.b=v"`` -> ``(["a", "b"], v)`` with ``v`` parsed as YAML (a plain string where it is not YAML)."""
    key, sep, raw = item.partition("=")
    if not sep:
        raise ConfigError(f"{flag} '{item}': expected KEY.PATH=VALUE")
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"{flag} '{item}': empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    return parts, value


def apply_sets(data: dict[str, Any], items: Iterable[str], flag: str = "--set") -> dict[str, Any]:
    """A copy of ``data`` with every ``KEY.PATH=VALUE`` of ``items`` assigned (missing sections are created)."""
    data = copy.deepcopy(data)
    for item in items:
        parts, value = parse_set(item, flag)
        node = data
        for i, part in enumerate(parts[:-1]):
            nxt = node.get(part)
            if nxt is None:
                nxt = {}
            if not isinstance(nxt, dict):
                section = ".".join(parts[: i + 1])
                raise ConfigError(f"{flag} {'.'.join(parts)}: '{section}' is not a section")
            node[part] = nxt
            node = nxt
        node[parts[-1]] = value
    return data
