"""Importers: other people's episode files -> our episode files (``cogrobot data import``).

- ``aloha-hdf5``: ACT / RDT / ALOHA files as they are: ``observations/images/<cam>`` either raw
  (T, H, W, 3) uint8 or JPEG-encoded per frame (RDT's AgileX data, ACT's ``compress`` option), plus
  ``observations/qpos`` and ``action``.
- ``robomind-hdf5``: RoboMIND: ``puppet/joint_position`` (state), ``master/joint_position`` (the
  teleop leader = action; without it the next puppet state), ``observations/rgb_images/<cam>``
  JPEG-compressed frames.
- ``lerobot``: a LeRobotDataset v3 folder (see :mod:`cogrobot.data.lerobot`).

The instruction comes from the file (attribute ``instruction``, or a ``language_raw`` /
``instruction`` dataset) or else from ``--instruction``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cogrobot.core.errors import DataError, choices
from cogrobot.core.types import Episode
from cogrobot.data.episodes import BadEpisodes, list_episodes, write_episode
from cogrobot.data.frames import decode_frames
from cogrobot.data.lerobot import iter_lerobot


def _instruction(f, default: str | None) -> str:
    text = f.attrs.get("instruction")
    for key in ("language_raw", "instruction"):
        if text is None and key in f:
            value = f[key][()]
            value = value[0] if np.ndim(value) else value
            text = value.decode() if isinstance(value, bytes) else str(value)
    text = text.decode() if isinstance(text, bytes) else text
    return str(text if text is not None else (default or ""))


def _open(path: Path):
    import h5py

    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise DataError(
            f"{path}: not a readable HDF5 file (truncated or corrupt): {' '.join(str(exc).split())[:160]}"
        ) from None


def _cameras(f, group: str, camera: str | None, path: Path) -> list[str]:
    if group not in f:
        raise DataError(f"{path}: missing key '{group}'")
    cams = sorted(f[group])
    if camera is not None and camera not in cams:
        raise DataError(f"{path}: unknown camera '{camera}'; valid cameras: {choices(cams)}")
    return [camera] if camera else cams


def _need(f, key: str, path: Path) -> np.ndarray:
    if key not in f:
        raise DataError(f"{path}: missing key '{key}'")
    try:
        return np.asarray(f[key][()], dtype=np.float32)
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: corrupt dataset '{key}': {exc}") from None


def _episode(path: Path, f, images, qpos, action, instruction, embodiment, default_fps: float, fmt: str) -> Episode:
    """The Episode of an imported file ``f`` (its fps attribute, else ``default_fps``), validated."""
    ep = Episode(
        images=images,
        qpos=qpos,
        action=action,
        instruction=_instruction(f, instruction),
        embodiment=embodiment,
        fps=float(f.attrs.get("fps", default_fps)),
        attrs={"source": str(path), "source_format": fmt},
    )
    ep.validate(str(path))
    return ep


def read_aloha(
    path: Path, camera: str | None = None, instruction: str | None = None, embodiment: str = "aloha"
) -> Episode:
    """One ACT/RDT/ALOHA HDF5 file (raw or JPEG frames) -> Episode."""
    with _open(path) as f:
        cams = _cameras(f, "observations/images", camera, path)
        qpos, action = _need(f, "observations/qpos", path), _need(f, "action", path)
        images = {c: decode_frames(f[f"observations/images/{c}"], f"{path}:{c}") for c in cams}
        return _episode(path, f, images, qpos, action, instruction, embodiment, 50.0, "aloha-hdf5")


def read_robomind(
    path: Path, camera: str | None = None, instruction: str | None = None, embodiment: str = "agilex"
) -> Episode:
    """One RoboMIND trajectory.hdf5 -> Episode (action = master arm, else the next puppet state)."""
    with _open(path) as f:
        cams = _cameras(f, "observations/rgb_images", camera, path)
        qpos = _need(f, "puppet/joint_position", path)
        if "master/joint_position" in f:
            action = _need(f, "master/joint_position", path)
        else:
            action = np.concatenate([qpos[1:], qpos[-1:]], axis=0)
        images = {c: decode_frames(f[f"observations/rgb_images/{c}"], f"{path}:{c}") for c in cams}
        return _episode(path, f, images, qpos, action, instruction, embodiment, 30.0, "robomind-hdf5")


def _hdf5_reader(read: Callable) -> Callable[..., Iterator[tuple[str, Episode | DataError]]]:
    def iterate(src, camera=None, instruction=None, embodiment=None):
        src = Path(src)
        for p in list_episodes(src):
            name = p.relative_to(src).with_suffix("").as_posix() if src.is_dir() else p.stem
            kwargs = {"embodiment": embodiment} if embodiment else {}
            try:
                yield name, read(p, camera=camera, instruction=instruction, **kwargs)
            except DataError as exc:
                yield name, exc

    return iterate


def _lerobot_reader(src, camera=None, instruction=None, embodiment=None):
    yield from iter_lerobot(src, camera=camera, instruction=instruction, embodiment=embodiment)


#: format name -> reader(src, camera, instruction, embodiment) yielding (name, Episode or DataError).
FORMATS: dict[str, Callable] = {
    "aloha-hdf5": _hdf5_reader(read_aloha),
    "robomind-hdf5": _hdf5_reader(read_robomind),
    "lerobot": _lerobot_reader,
}


def import_episodes(
    src,
    fmt: str,
    out,
    camera: str | None = None,
    instruction: str | None = None,
    embodiment: str | None = None,
    strict: bool = False,
    progress: bool = True,
) -> dict:
    """Convert every episode of ``src`` in format ``fmt`` into ``out``/<name>.hdf5; return counts and errors."""
    if fmt not in FORMATS:
        raise DataError(f"unknown import format '{fmt}'; valid formats: {choices(FORMATS)}")
    out = Path(out)
    written, bad = [], BadEpisodes(strict)
    # closed on an error too (a full disk, --strict), so that the error's line starts on a line of its own
    with tqdm(desc=f"import {fmt}", unit="episode", disable=not progress, dynamic_ncols=True) as bar:
        for name, ep in FORMATS[fmt](src, camera=camera, instruction=instruction, embodiment=embodiment):
            if isinstance(ep, DataError):
                bad.skip(name, ep)
            else:
                target = out / f"{name}.hdf5"
                write_episode(target, ep)  # atomic; a full disk: a one-line error naming target, no temp file
                written.append(str(target))
            bar.update()
            bar.set_postfix(ok=len(written), bad=len(bad.bad))
    if not written and not bad.bad:
        raise DataError(f"{src}: no episodes found for format '{fmt}'")
    if not written:
        raise bad.none_usable(src)
    return {"format": fmt, "out": str(out), "episodes": len(written), **bad.summary(), "files": written}
