"""Save and load components as ``config.json`` + ``model.safetensors`` (nothing pickled).

``config.json`` holds the plugin ``kind`` and ``type``, its validated config and the keyword
arguments it was constructed with (``Component.init_args``); a nested component (a generator's
conditioner) is stored the same way inside it, so loading rebuilds the whole object by name.

``config.json`` also records the digest of each weights file written beside it
(``"weights": {"model.safetensors": "xxh3_128:<hex>"}``); loading checks it when present (files
saved before digests existed still load), so bytes changed inside a file are an error, not silently
wrong weights. Weights are read through :func:`cogrobot.weights.read_weights`: a truncated or
corrupt file, a digest mismatch or NaN/inf tensors are a one-line DataError naming the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from cogrobot import __version__
from cogrobot.core import Component
from cogrobot.core.errors import DataError
from cogrobot.io import read_json, write_json
from cogrobot.weights import read_weights, save_weights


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
        digest = save_weights(state, directory / "model.safetensors", metadata={"cogrobot_version": __version__})
        weights = {"weights": {"model.safetensors": digest}}
    else:
        weights = {}
    write_json(directory / "config.json", {"cogrobot_version": __version__, **describe(component), **weights})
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
        digests = desc.get("weights")
        digest = digests.get("model.safetensors") if isinstance(digests, dict) else None
        state = read_weights(weights, device=map_location, digest=digest)
        why = _format_error(component, state)  # weights of another layout: say so, not which tensors lack
        if why:
            raise DataError(f"{weights}: {why}")
        own = set(component.state_dict())
        missing, unexpected = own - state.keys(), state.keys() - own
        if missing:
            raise DataError(f"{weights}: missing tensors {sorted(missing)[:5]} for {desc['kind']} '{desc['type']}'")
        try:
            component.load_state_dict({k: state[k] for k in own})
        except RuntimeError as exc:  # a tensor of another shape: another config than config.json says
            first = " ".join(str(exc).split())[:200]
            raise DataError(
                f"{weights}: does not fit {desc['kind']} '{desc['type']}' of config.json: {first}"
            ) from None
        if unexpected:
            component.checkpoint_extras = {k: state[k] for k in unexpected}
    return component
