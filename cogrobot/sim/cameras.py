"""MuJoCo cameras: the names of a scene's, one placed by where it looks (look_at), and the check of a
simulator's ``extra_cameras`` against them.

A simulator renders its ``camera`` into ``Observation.image`` and, when its ``extra_cameras`` list is not
empty, each of those cameras into ``Observation.views`` (same size, same renderer): the extra views that
``cogrobot sim demos --extra-cameras`` records and a multi-view policy sees in closed loop.
"""

from __future__ import annotations

import numpy as np

from cogrobot.core.errors import ConfigError, choices


def look_at(pos, target) -> list[float]:
    """MuJoCo ``xyaxes`` of a camera at ``pos`` looking at ``target`` with world z up.

    A ValueError for a camera on its target or looking straight up or down (world z gives no image x axis
    then: tilt it a little, as the realman scene's ``top`` camera is).
    """
    z = np.asarray(pos, float) - np.asarray(target, float)
    x = np.cross([0.0, 0.0, 1.0], z)
    if np.linalg.norm(x) < 1e-9 * max(1.0, float(np.linalg.norm(z))):
        raise ValueError(f"look_at: a camera at {list(pos)} looking at {list(target)} has no image x axis with z up")
    z /= np.linalg.norm(z)
    x /= np.linalg.norm(x)
    return [*x, *np.cross(z, x)]


def camera_names(model) -> list[str]:
    """The cameras of a MuJoCo ``MjModel``, in model order."""
    return [model.camera(i).name for i in range(model.ncam)]


def check_cameras(simulator: str, camera: str, extra: list[str], valid: list[str]) -> None:
    """A one-line :class:`ConfigError` unless the observation ``camera`` and every name in ``extra`` are
    cameras of the scene (``valid``), none of ``extra`` repeats and none is ``camera`` itself."""
    if camera not in valid:
        raise ConfigError(
            f"simulator '{simulator}': field 'camera': unknown camera '{camera}'; valid cameras: {choices(valid)}"
        )
    for name in extra:
        if name not in valid:
            raise ConfigError(
                f"simulator '{simulator}': field 'extra_cameras': unknown camera '{name}'; "
                f"valid cameras: {choices(valid)}"
            )
    if camera in extra:
        raise ConfigError(
            f"simulator '{simulator}': field 'extra_cameras' repeats the observation camera '{camera}' "
            "(its frames are the observation image already)"
        )
    dup = sorted({c for c in extra if extra.count(c) > 1})
    if dup:
        raise ConfigError(f"simulator '{simulator}': field 'extra_cameras' names camera '{dup[0]}' more than once")
