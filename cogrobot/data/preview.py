"""Previews of a prepared dataset: an image grid and an animation of clips beside their flow videos."""

from __future__ import annotations

import numpy as np

from cogrobot.core.errors import DataError
from cogrobot.data.store import open_split, read_manifest
from cogrobot.media import ANIMATION_SUFFIXES, IMAGE_SUFFIXES, checked_path, tile_images, write_animation, write_image


def _pick(n_total: int, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n_total, size=min(n, n_total), replace=False))


def preview_dataset(
    root, out, split: str = "train", clips: int = 4, columns: int = 5, seed: int = 0, fps: float = 8.0, scale: int = 2
) -> dict:
    """Write ``out`` (.png grid, .gif or .mp4 animation) and its partner (the other kind) beside it.

    Grid: one row pair per clip, ``columns`` evenly spaced frames, RGB row above its flow-video row.
    Animation: every clip's RGB above its flow video, side by side, playing the 17 frames.
    """
    out = checked_path(out, IMAGE_SUFFIXES + ANIMATION_SUFFIXES)
    read_manifest(root)
    a = open_split(root, split)
    n = len(a["start"])
    if n == 0:
        raise DataError(f"{root}: split '{split}' has no clips to preview")
    idx = _pick(n, clips, seed)
    frames, flows = np.asarray(a["frames"][idx]), np.asarray(a["flow_video"][idx])  # (k, F, S, S, 3)
    k, f = frames.shape[:2]

    cols = np.linspace(0, f - 1, min(columns, f)).round().astype(int)
    pairs = [([frames[i, c] for c in cols], [flows[i, c] for c in cols]) for i in range(k)]  # RGB row, flow row
    grid = tile_images([row for pair in pairs for row in pair], scale=scale)
    anim = [tile_images([list(frames[:, t]), list(flows[:, t])], scale=scale) for t in range(f)]
    anim = np.stack(anim)
    suffix = out.suffix.lower()
    grid_path = out if suffix == ".png" else out.with_suffix(".png")
    anim_path = out if suffix in (".gif", ".mp4") else out.with_suffix(".gif")
    write_image(grid_path, grid)
    write_animation(anim_path, anim, fps=fps)
    return {"grid": str(grid_path), "animation": str(anim_path), "clips": idx.tolist(), "split": split}
