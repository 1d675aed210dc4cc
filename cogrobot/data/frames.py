"""Frames of an HDF5 image dataset: raw (T, H, W, 3) uint8 or one JPEG/PNG per frame, all or some steps.

Shared by the episode reader (:mod:`cogrobot.data.episodes`) and the importers of other layouts
(:mod:`cogrobot.data.importers`). Only the steps asked for are read, inflated or decoded.
"""

from __future__ import annotations

import numpy as np

from cogrobot.core.errors import DataError


def decode_frames(data, source: str, steps: np.ndarray | None = None) -> np.ndarray:
    """Raw (T, H, W, 3) uint8 frames, or per-frame JPEG/PNG bytes ((T,) vlen or (T, L) padded) -> (T, H, W, 3) RGB.

    ``steps`` (sorted, within range) returns only those frames, and only those are decompressed or
    decoded; None returns all.
    """
    import cv2

    if steps is not None and data.ndim == 4 and data.shape[-1] == 3:
        return _raw_frames_at(data, np.asarray(steps))
    arr = data[()] if steps is None else _rows_at(data, np.asarray(steps))
    if arr.ndim == 4 and arr.shape[-1] == 3:
        return np.asarray(arr, dtype=np.uint8)
    if arr.ndim not in (1, 2):
        raise DataError(f"{source}: frames must be (T, H, W, 3) or encoded bytes per frame, got shape {arr.shape}")
    frames = []
    for t, buf in zip(range(len(arr)) if steps is None else steps, arr):
        raw = np.frombuffer(buf if isinstance(buf, bytes) else np.asarray(buf, dtype=np.uint8).tobytes(), np.uint8)
        img = cv2.imdecode(raw, cv2.IMREAD_COLOR) if raw.size else None
        if img is None:
            raise DataError(f"{source}: frame {t} is not a decodable JPEG/PNG image")
        frames.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    if len({f.shape for f in frames}) > 1:
        raise DataError(f"{source}: frames have different sizes")
    return np.stack(frames) if frames else np.zeros((0, 1, 1, 3), np.uint8)


def _rows_at(data, steps: np.ndarray) -> np.ndarray:
    """``data[steps]`` for sorted steps: one read of the range they span (h5py's fancy indexing is slow)."""
    if not steps.size:
        return data[0:0]
    return data[int(steps[0]) : int(steps[-1]) + 1][steps - steps[0]]


def _inflater():
    """(inflate(buf, size) -> bytes, the errors it raises): libdeflate (about 2x zlib) when installed, else zlib."""
    import zlib

    try:
        import deflate
    except ImportError:  # a platform without its wheel: zlib does the same, slower
        return (lambda buf, size: zlib.decompress(buf)), (zlib.error,)
    return deflate.zlib_decompress, (deflate.DeflateError, zlib.error)


def _raw_frames_at(data, steps: np.ndarray) -> np.ndarray:
    """Frames ``steps`` of a raw (T, H, W, 3) dataset.

    Our files (and ACT's) store one frame per chunk, plain or deflate-compressed: those chunks are
    read directly and inflated here (by libdeflate, without the GIL), without h5py's per-selection
    overhead. Any other layout or filter, and any chunk that cannot be read or inflated so (e.g. never
    written, or damaged), goes through h5py, which fills unwritten chunks and reports real damage.
    """
    from h5py import h5z

    shape, plist = data.shape[1:], data.id.get_create_plist()
    filters = [plist.get_filter(i)[0] for i in range(plist.get_nfilters())]
    if not (data.dtype == np.uint8 and data.chunks == (1, *shape) and filters in ([], [h5z.FILTER_DEFLATE])):
        return np.asarray(_rows_at(data, steps), dtype=np.uint8)
    inflate, errors = _inflater()
    size = int(np.prod(shape))
    out = np.empty((len(steps), *shape), np.uint8)
    for k, t in enumerate(steps):
        try:
            mask, buf = data.id.read_direct_chunk((int(t), 0, 0, 0))
            if filters and not mask & 1:  # bit 0 set: this chunk was stored without the deflate filter
                buf = inflate(buf, size)
            out[k] = np.frombuffer(buf, np.uint8).reshape(shape)
        except (OSError, ValueError, *errors):
            out[k] = data[int(t)]  # h5py's own path, which fills unwritten chunks and reports real damage
    return out
