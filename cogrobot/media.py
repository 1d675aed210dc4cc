"""Pictures and animations for people, in one place: PNG, GIF and MP4 as bytes or as files.

Frames are ``(H, W, 3)`` uint8 RGB images; a video is ``(T, H, W, 3)`` uint8 (or a list of frames).
Files are written atomically (temp file, then rename) with the format chosen by the suffix, and a
wrong suffix is a one-line error naming the path and the valid ones. GIFs loop forever; MP4s are
H.264 through imageio-ffmpeg (frames are padded to even sizes, as the codec needs).
"""

from __future__ import annotations

import io
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cogrobot.core.errors import ConfigError
from cogrobot.io import write_bytes

IMAGE_SUFFIXES = (".png",)
ANIMATION_SUFFIXES = (".gif", ".mp4")


# ------------------------------------------------------------------ arranging frames
def upscale(image: np.ndarray, scale: int) -> np.ndarray:
    """Enlarge an image (or every frame of a video) ``scale`` times with nearest pixels."""
    return image.repeat(scale, -3).repeat(scale, -2) if scale > 1 else image


def strip(frames: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
    """(F, H, W, 3) -> (H, F * W, 3): the frames side by side."""
    return np.concatenate(list(frames), axis=1)


def tile_images(rows: list[list[np.ndarray]], pad: int = 2, scale: int = 1) -> np.ndarray:
    """Rows of equal-size (H, W, 3) uint8 images -> one image, ``pad`` white pixels apart, enlarged ``scale`` times."""
    h, w = rows[0][0].shape[:2]
    out = np.full((len(rows) * (h + pad) + pad, max(len(r) for r in rows) * (w + pad) + pad, 3), 255, np.uint8)
    for r, row in enumerate(rows):
        for c, im in enumerate(row):
            y, x = pad + r * (h + pad), pad + c * (w + pad)
            out[y : y + h, x : x + w] = im
    return upscale(out, scale)


# ------------------------------------------------------------------ encoding
def png_bytes(image: np.ndarray, captions: Sequence[str] = ()) -> bytes:
    """(H, W, 3) uint8 -> PNG bytes, with one line of black text per caption on white under the image."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(np.ascontiguousarray(image))
    if captions:
        line = 12
        framed = Image.new("RGB", (img.width, img.height + line * len(captions) + 4), (255, 255, 255))
        framed.paste(img, (0, 0))
        draw = ImageDraw.Draw(framed)
        for k, text in enumerate(captions):
            draw.text((4, img.height + 2 + k * line), text, fill=(0, 0, 0))
        img = framed
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def gif_bytes(frames: np.ndarray | Sequence[np.ndarray], fps: float = 8.0) -> bytes:
    """(T, H, W, 3) uint8 -> an endlessly looping animated GIF."""
    from PIL import Image

    images = [Image.fromarray(np.ascontiguousarray(f)) for f in frames]
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    return buf.getvalue()


def mp4_bytes(frames: np.ndarray | Sequence[np.ndarray], fps: float = 8.0) -> bytes:
    """(T, H, W, 3) uint8 -> H.264 MP4 bytes (frames padded with black to even sizes)."""
    import imageio_ffmpeg

    frames = np.stack(list(frames))
    h, w = frames.shape[1:3]
    ph, pw = h % 2, w % 2
    if ph or pw:
        frames = np.pad(frames, ((0, 0), (0, ph), (0, pw), (0, 0)))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "video.mp4"
        writer = imageio_ffmpeg.write_frames(
            str(path),
            (w + pw, h + ph),
            fps=fps,
            codec="libx264",
            pix_fmt_out="yuv420p",
            macro_block_size=1,
            ffmpeg_log_level="error",
            output_params=["-f", "mp4"],
        )
        writer.send(None)
        for f in frames:
            writer.send(np.ascontiguousarray(f))
        writer.close()
        return path.read_bytes()


def animation_bytes(frames, fmt: str, fps: float = 8.0) -> bytes:
    """(T, H, W, 3) uint8 -> ``gif`` or ``mp4`` bytes."""
    if fmt == "gif":
        return gif_bytes(frames, fps)
    if fmt == "mp4":
        return mp4_bytes(frames, fps)
    raise ConfigError(f"unknown video format '{fmt}'; valid formats: gif, mp4")


# ------------------------------------------------------------------ files
def checked_path(path: str | Path, suffixes: tuple[str, ...], flag: str = "--out") -> Path:
    """``path`` when its suffix is one of ``suffixes``; else a one-line error naming the flag and the valid ones."""
    path = Path(path)
    if path.suffix.lower() not in suffixes:
        raise ConfigError(f"{flag} {path}: give a {' or '.join(suffixes)} file")
    return path


def write_image(path: str | Path, image: np.ndarray, scale: int = 1, captions: Sequence[str] = (), flag: str = "--out"):
    """Write one (H, W, 3) uint8 image as PNG, atomically; returns the path."""
    path = checked_path(path, IMAGE_SUFFIXES, flag)
    write_bytes(path, png_bytes(upscale(image, scale), captions))
    return path


def write_animation(path: str | Path, frames, fps: float = 8.0, scale: int = 1, flag: str = "--out") -> Path:
    """Write (T, H, W, 3) uint8 frames as a looping GIF or an MP4 (by the suffix), atomically; returns the path."""
    path = checked_path(path, ANIMATION_SUFFIXES, flag)
    frames = np.stack([upscale(np.asarray(f), scale) for f in frames])
    write_bytes(path, animation_bytes(frames, path.suffix.lower()[1:], fps))
    return path
