"""Save and load components as ``config.json`` + ``model.safetensors`` (nothing pickled).

``config.json`` holds the plugin ``kind`` and ``type``, its validated config and the keyword
arguments it was constructed with (``Component.init_args``); a nested component (a generator's
conditioner) is stored the same way inside it, so loading rebuilds the whole object by name.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from cogrobot import __version__
from cogrobot.core import Component
from cogrobot.core.errors import DataError
from cogrobot.io import atomic_path, read_json, write_json


def describe(component: Component) -> dict[str, Any]:
    """JSON description sufficient to rebuild ``component`` through the registry."""
    init = {}
    for key, value in component.init_args().items():
        init[key] = describe(value) if isinstance(value, Component) else value
    return {
        "kind": component.kind,
        "type": component.name,
        "config": component.config.model_dump(mode="json"),
        "init": init,
    }


def rebuild(desc: dict[str, Any], registry) -> Component:
    """Inverse of :func:`describe` (fresh weights), every component looked up by name in ``registry``."""
    init = {
        k: rebuild(v, registry) if isinstance(v, dict) and {"kind", "type", "config"} <= v.keys() else v
        for k, v in desc.get("init", {}).items()
    }
    return registry.build(desc["kind"], desc["type"], desc["config"], **init)


def save(component: Component, directory: str | Path, extra: dict[str, torch.Tensor] | None = None) -> Path:
    """Write ``config.json`` and, for torch modules, ``model.safetensors`` (each atomically)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if isinstance(component, torch.nn.Module):
        state = {k: v.detach().contiguous().cpu() for k, v in component.state_dict().items()}
        state.update(extra or {})
        with atomic_path(directory / "model.safetensors") as tmp:
            save_file(state, str(tmp), metadata={"cogrobot_version": __version__})
    write_json(directory / "config.json", {"cogrobot_version": __version__, **describe(component)})
    return directory


def _format_error(component: torch.nn.Module, state: dict[str, torch.Tensor]) -> str | None:
    """What a submodule with ``format_error(state, prefix)`` (weights that know their format) says of ``state``."""
    for name, module in component.named_modules():
        check = getattr(module, "format_error", None)
        why = check(state, f"{name}." if name else "") if callable(check) else None
        if why:
            return why
    return None


def load(directory: str | Path, registry, map_location: str = "cpu") -> Component:
    """Rebuild a saved component by name and load its weights (strictly: every tensor must match)."""
    directory = Path(directory)
    cfg_path = directory / "config.json"
    desc = read_json(cfg_path, missing=f"{cfg_path}: no such checkpoint config")
    component = rebuild(desc, registry)
    if isinstance(component, torch.nn.Module):
        weights = directory / "model.safetensors"
        if not weights.is_file():
            raise DataError(f"{weights}: missing weights file")
        state = load_file(str(weights), device=map_location)
        why = _format_error(component, state)  # weights of another layout: say so, not which tensors lack
        if why:
            raise DataError(f"{weights}: {why}")
        own = set(component.state_dict())
        missing, unexpected = own - state.keys(), state.keys() - own
        if missing:
            raise DataError(f"{weights}: missing tensors {sorted(missing)[:5]} for {desc['kind']} '{desc['type']}'")
        component.load_state_dict({k: state[k] for k in own})
        if unexpected:
            component.checkpoint_extras = {k: state[k] for k in unexpected}
    return component
