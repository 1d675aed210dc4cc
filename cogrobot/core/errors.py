"""User-facing errors: one line that names the file, field or plugin and the valid choices."""

from __future__ import annotations


class CogrobotError(Exception):
    """An error caused by the user's input; the CLI prints it on one line and exits 2."""

    exit_code = 2


class ConfigError(CogrobotError):
    """A config file, field or value is wrong."""


class PluginError(CogrobotError):
    """A plugin is unknown, broken, disabled or collides with another."""


class DataError(CogrobotError):
    """An episode or dataset file is missing, corrupt or inconsistent."""


class DiskFullError(CogrobotError):
    """A write ran out of disk space or quota (ENOSPC, EDQUOT); the message names the path.

    Not a DataError: a full disk is not a bad episode, so no reader skips it as one.
    """


def choices(names) -> str:
    """Format a list of valid names for an error message."""
    names = sorted(names)
    return ", ".join(names) if names else "(none)"


def require(module: str, who: str, extra: str):
    """``import module`` for ``who`` (e.g. "embodiment 'aloha'"), or a PluginError saying how to install it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise PluginError(f"{who} needs {module} (pip install 'cogrobot[{extra}]'): {exc}") from None
