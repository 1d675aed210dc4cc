"""Side-by-side animated GIFs for reports: labelled panels of equal-length videos, one frame per step.

A panel is a video ``(F, 3, H, W)`` or ``(F, H, W, 3)``, uint8 or float in [0, 1] (torch or numpy),
or None for "not produced by this run" (drawn as a grey panel with 'n/a'). Panels are resized to
the first panel's height (nearest neighbour) and a shorter panel holds its last frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GAP = 2  # pixels of grey between panels (white flow panels need a visible edge)
GAP_COLOUR = 128


@dataclass
class Animation:
    """One report animation: a title, labelled panels (label, video or None) and an optional caption."""

    title: str
    panels: list[tuple[str, object]]
    caption: str = ""
    fps: float = 8.0


def to_frames(video) -> np.ndarray:
    """Any supported video layout -> (F, H, W, 3) uint8."""
    x = video.detach().cpu().numpy() if hasattr(video, "detach") else np.asarray(video)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4:
        raise ValueError(f"a panel video must be (F, 3, H, W) or (F, H, W, 3), got shape {x.shape}")
    if x.shape[-1] != 3 and x.shape[1] == 3:
        x = x.transpose(0, 2, 3, 1)
    if x.shape[-1] != 3:
        raise ValueError(f"a panel video needs 3 colour channels, got shape {x.shape}")
    if x.dtype == np.uint8:
        return np.ascontiguousarray(x)
    x = x.astype(np.float32)
    if x.min() < -1e-3 or x.max() > 1 + 1e-3:
        raise ValueError(f"float panel values must lie in [0, 1], got [{x.min():.3g}, {x.max():.3g}]")
    return np.clip(np.rint(x * 255), 0, 255).astype(np.uint8)


def _placeholder(h: int, w: int, n: int) -> np.ndarray:
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (w, h), (200, 200, 200))
    ImageDraw.Draw(img).text((w // 2, h // 2), "n/a", fill=(90, 90, 90), anchor="mm")
    return np.repeat(np.asarray(img)[None], n, axis=0)


def _resize(frames: np.ndarray, h: int) -> np.ndarray:
    if frames.shape[1] == h:
        return frames
    from PIL import Image

    w = max(1, round(frames.shape[2] * h / frames.shape[1]))
    return np.stack([np.asarray(Image.fromarray(f).resize((w, h), Image.NEAREST)) for f in frames])


def side_by_side(panels: list[object]) -> np.ndarray:
    """Panels -> (F, H, W_total, 3) uint8 with grey gaps; F is the longest panel's length."""
    videos = [to_frames(p) if p is not None else None for p in panels]
    real = [v for v in videos if v is not None]
    if not real:
        raise ValueError("an animation needs at least one panel with a video")
    h, n = real[0].shape[1], max(len(v) for v in real)
    w_default = real[0].shape[2]
    cols = []
    for v in videos:
        v = _placeholder(h, w_default, n) if v is None else _resize(v, h)
        if len(v) < n:
            v = np.concatenate([v, np.repeat(v[-1:], n - len(v), axis=0)])
        cols.append(v)
        cols.append(np.full((n, h, GAP, 3), GAP_COLOUR, np.uint8))
    return np.concatenate(cols[:-1], axis=2)
