"""Flow <-> flow video: the Middlebury colour wheel, direction ``atan2(-v, -u)``, magnitude in saturation.

A flow map (H, W, 2) of pixel displacements (u, v) becomes an RGB image: the hue says the direction,
``theta = atan2(-v, -u)`` placed on the Middlebury/RAFT wheel (red, yellow, green, cyan, blue,
magenta with the wheel's 15/6/4/11/13/6 segment lengths); the saturation says the magnitude,
``s = clip(|f| / max_mag, 0, 1) ** gamma`` (white = no motion). A flow video is a white frame
(zero flow from frame 0 to itself) followed by the encoded f_{0->i}, i = 1..N.

Two wheels (``wheel``, a dataset's ``data.flow_wheel``; :data:`WHEELS`):

- ``cogrobot`` (the default): exactly piecewise linear between the six key colours at positions
  ``(theta / pi + 1) / 2 * 55``, no integer rounding of its entries; uint8 colours are rounded.
- ``middlebury``: the common visualiser's wheel (the Middlebury flow code and the tools that copy it):
  positions scaled by 54 (``fk = (a + 1) / 2 * 54`` with ``a = theta / pi``, ``k0 = floor(fk)``, linear
  between entries ``k0`` and ``k0 + 1``) over its 55 integer entries (``floor(255 * i / 15)`` and so on
  per segment), and uint8 colours floored, so its flow videos decode here. At gamma 1 the two differ
  by up to 32 levels inside the wheel's segments and 43 next to theta = pi, where this one does not
  come back round to red.

With either wheel magnitudes past ``max_mag`` saturate instead of darkening, so every colour the
encoder makes decodes back to one flow: :func:`video_to_flow` inverts :func:`flow_to_video` up to
uint8 rounding. ``gamma < 1`` spends more of the saturation range on small motions, so a clip that
moves little is still visible and measurable under a dataset-wide ``max_mag`` (see docs/data.md).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from cogrobot.config.data import FLOW_WHEELS

#: Segment lengths of the Middlebury wheel in order RY, YG, GC, CB, BM, MR (55 entries in all).
SEGMENTS = (15, 6, 4, 11, 13, 6)  # RY, YG, GC, CB, BM, MR
NCOLS = sum(SEGMENTS)
_STARTS = np.cumsum((0,) + SEGMENTS[:-1])
_KNOTS = torch.tensor(np.cumsum((0,) + SEGMENTS), dtype=torch.float64)
_KEYS = torch.tensor([[1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1], [1, 0, 1], [1, 0, 0]], dtype=torch.float64)
DEFAULT_GAMMA = 0.5
#: The colour wheels a flow video can be drawn with (see the module docstring); the first is the default.
WHEELS = FLOW_WHEELS
DEFAULT_WHEEL = WHEELS[0]


def _check(wheel: str) -> str:
    if wheel not in WHEELS:
        raise ValueError(f"unknown flow colour wheel '{wheel}'; valid: {', '.join(WHEELS)}")
    return wheel


def _middlebury_entries() -> np.ndarray:
    """The common visualiser's 55 integer entries (55, 3): in each segment of ``n`` entries from key
    colour A to key colour B, entry i is ``255 * A + (B - A) * floor(255 * i / n)``."""
    rows = []
    for seg, n in enumerate(SEGMENTS):
        a, b = _KEYS[seg].numpy().astype(np.int64), _KEYS[seg + 1].numpy().astype(np.int64)
        rows += [255 * a + (b - a) * (255 * i // n) for i in range(n)]
    return np.stack(rows)


#: The middlebury wheel: entry j sits at turn fraction j / 54 (the last one, 54, at a full turn).
MIDDLEBURY = _middlebury_entries()


def wheel_color(position: torch.Tensor) -> torch.Tensor:
    """Wheel position in [0, NCOLS) -> (..., 3) fully saturated RGB in [0, 1], piecewise linear.

    The wheel interpolates linearly between its seven key colours (red, yellow, green, cyan, blue,
    magenta, red again) placed at the segment boundaries 0, 15, 21, 25, 36, 49, 55.
    """
    p = position % NCOLS
    knots = _KNOTS.to(p.device, p.dtype)
    keys = _KEYS.to(p.device, p.dtype)
    seg = torch.clamp(torch.bucketize(p, knots, right=True) - 1, 0, len(SEGMENTS) - 1)
    t = ((p - knots[seg]) / (knots[seg + 1] - knots[seg]))[..., None]
    return keys[seg] * (1 - t) + keys[seg + 1] * t


def middlebury_color(fraction: torch.Tensor) -> torch.Tensor:
    """Turn fraction ``(a + 1) / 2`` in [0, 1] -> (..., 3) fully saturated RGB in [0, 1] on the middlebury wheel:
    ``fk = fraction * 54``, ``k0 = floor(fk)``, linear from entry ``k0`` to entry ``(k0 + 1) % 55``."""
    entries = torch.as_tensor(MIDDLEBURY, dtype=fraction.dtype, device=fraction.device) / 255
    fk = fraction * (NCOLS - 1)
    k0 = torch.clamp(torch.floor(fk), 0, NCOLS - 1)
    f = (fk - k0)[..., None]
    k0 = k0.long()
    return entries[k0] * (1 - f) + entries[(k0 + 1) % NCOLS] * f


def flow_to_rgb(
    flow: torch.Tensor, max_mag: float | torch.Tensor, gamma: float = DEFAULT_GAMMA, wheel: str = DEFAULT_WHEEL
) -> torch.Tensor:
    """(..., 2, H, W) flow in pixels -> (..., 3, H, W) colours in [0, 1] on ``wheel`` (not quantised).

    ``max_mag`` is a float or a tensor broadcastable to (..., 1, 1, 1) (one scale per clip).
    """
    u, v = flow[..., 0, :, :], flow[..., 1, :, :]
    mag = torch.sqrt(u * u + v * v)
    scale = torch.as_tensor(max_mag, dtype=flow.dtype, device=flow.device)
    if scale.ndim:
        scale = scale.reshape(scale.shape[:-3] + scale.shape[-2:]) if scale.ndim >= 3 else scale
    sat = torch.clamp(mag / torch.clamp(scale, min=1e-8), 0, 1) ** gamma
    theta = torch.atan2(-v, -u)  # (-pi, pi]
    if _check(wheel) == "middlebury":
        col = middlebury_color((theta / math.pi + 1) / 2)
    else:
        col = wheel_color((theta / math.pi + 1) / 2 * NCOLS)  # (..., H, W, 3)
    col = 1 - sat[..., None] * (1 - col)
    return col.movedim(-1, -3)


def _hue_position(c: torch.Tensor) -> torch.Tensor:
    """(..., 3) colours in [0, 1] -> their position on the cogrobot wheel in [0, NCOLS] by hue."""
    hi, _ = c.max(-1)
    lo, _ = c.min(-1)
    # Undo the desaturation: pure wheel colour has max 1 and min 0; rescale the channel spread.
    w = (c - lo[..., None]) / torch.clamp(hi - lo, min=1e-6)[..., None]
    r, g, b = w[..., 0], w[..., 1], w[..., 2]
    imax, imin = c.argmax(-1), c.argmin(-1)
    pos = torch.zeros_like(r)
    cases = (  # (max channel, min channel, segment, t)
        (0, 2, 0, g),
        (1, 2, 1, 1 - r),
        (1, 0, 2, b),
        (2, 0, 3, 1 - g),
        (2, 1, 4, r),
        (0, 1, 5, 1 - b),
    )
    for cmax, cmin, seg, t in cases:
        m = (imax == cmax) & (imin == cmin)
        pos = torch.where(m, float(_STARTS[seg]) + t * SEGMENTS[seg], pos)
    return pos


def _middlebury_inverse() -> tuple[torch.Tensor, torch.Tensor]:
    """Knots of the map from a colour's hue position (:func:`_hue_position`) to its middlebury turn fraction:
    the positions of the 55 entries (red, entry 0, at 0) and their fractions j / 54."""
    pos = _hue_position(torch.as_tensor(MIDDLEBURY, dtype=torch.float64) / 255)
    pos[0] = 0.0  # red: the start of the wheel (its hue position is also the end, 55)
    assert bool((pos[1:] > pos[:-1]).all()), "the middlebury entries must go round the hue circle in order"
    return pos, torch.arange(NCOLS, dtype=torch.float64) / (NCOLS - 1)


_MB_POS, _MB_FRACTION = _middlebury_inverse()


def _interp(x: torch.Tensor, xp: torch.Tensor, fp: torch.Tensor) -> torch.Tensor:
    """Piecewise-linear ``fp(xp)`` at ``x``, held at the end values outside ``xp``'s range (like ``np.interp``)."""
    xp, fp = xp.to(x.device, x.dtype), fp.to(x.device, x.dtype)
    i = torch.clamp(torch.bucketize(x, xp, right=True) - 1, 0, len(xp) - 2)
    t = torch.clamp((x - xp[i]) / (xp[i + 1] - xp[i]), 0, 1)
    return fp[i] + t * (fp[i + 1] - fp[i])


def rgb_to_flow(
    rgb: torch.Tensor, max_mag: float | torch.Tensor, gamma: float = DEFAULT_GAMMA, wheel: str = DEFAULT_WHEEL
) -> torch.Tensor:
    """(..., 3, H, W) colours in [0, 1] on ``wheel`` -> (..., 2, H, W) flow in pixels; inverse of :func:`flow_to_rgb`.

    Colours off the wheel (e.g. from a generator) decode to the nearest direction by hue; on the
    middlebury wheel, the hues between its last entry and red (which it never draws) decode to
    theta = pi, the direction of both.
    """
    c = torch.clamp(rgb.movedim(-3, -1), 0, 1)  # (..., H, W, 3)
    lo, _ = c.min(-1)
    sat = torch.clamp(1 - lo, 0, 1)
    pos = _hue_position(c)
    if _check(wheel) == "middlebury":
        theta = _interp(pos, _MB_POS, _MB_FRACTION) * 2 * math.pi - math.pi
    else:
        theta = pos / NCOLS * 2 * math.pi - math.pi
    scale = torch.as_tensor(max_mag, dtype=c.dtype, device=c.device)
    if scale.ndim >= 3:
        scale = scale.reshape(scale.shape[:-3] + scale.shape[-2:])
    mag = scale * sat ** (1.0 / gamma)
    u, v = -mag * torch.cos(theta), -mag * torch.sin(theta)
    return torch.stack([u, v], dim=-3)


_LUT_STEPS = 128  # table entries per wheel position unit: colour error < 0.3 of a uint8 level
_LUT = np.stack(
    [np.interp(np.arange(NCOLS * _LUT_STEPS + 1) / _LUT_STEPS, _KNOTS.numpy(), _KEYS.numpy()[:, c]) for c in range(3)],
    -1,
).astype(np.float32)


def _middlebury_lut() -> np.ndarray:
    """The middlebury wheel (0..255, float64) on the table's grid: index i is turn fraction i / (NCOLS * _LUT_STEPS)."""
    fk = np.arange(NCOLS * _LUT_STEPS + 1) * (NCOLS - 1) / (NCOLS * _LUT_STEPS)
    k0 = np.floor(fk).astype(np.int64)
    f = (fk - k0)[:, None]
    return MIDDLEBURY[k0] * (1 - f) + MIDDLEBURY[(k0 + 1) % NCOLS] * f


#: Per wheel, 255 * (1 - wheel colour) per channel on the table's grid: what full saturation takes off white.
_FADE = {
    "cogrobot": [np.ascontiguousarray(255 * (1 - _LUT[:, c])) for c in range(3)],
    "middlebury": [np.ascontiguousarray(255 - _middlebury_lut()[:, c], dtype=np.float32) for c in range(3)],
}
#: Added before the cast to uint8 truncates: + 0.5 rounds (cogrobot); the middlebury wheel floors, as
#: the common tool does (the small guard keeps exact integers from float32 error falling a level).
_QUANTISE = {"cogrobot": 0.5, "middlebury": 1e-4}


def flow_to_video(
    flow: np.ndarray, max_mag: float, gamma: float = DEFAULT_GAMMA, wheel: str = DEFAULT_WHEEL
) -> np.ndarray:
    """(N, H, W, 2) float flows f_{0->i} -> (N + 1, H, W, 3) uint8 flow video with a white frame first.

    The colours of :func:`flow_to_rgb` on ``wheel`` (within one uint8 level; rounded on the cogrobot
    wheel, floored on the middlebury one), computed in numpy and OpenCV from a fine table of the wheel:
    fast, and free of torch's thread contention on a busy CPU.
    """
    flow = np.asarray(flow)
    out = np.empty((flow.shape[0] + 1, *flow.shape[1:3], 3), dtype=np.uint8)
    encode_flow_video(flow, max_mag, gamma, out=out, wheel=wheel)
    return out


#: Table entries per radian: the wheel index of a flow direction is ``round(angle * _PER_RAD)``.
_PER_RAD = NCOLS * _LUT_STEPS / (2 * math.pi)


def flow_polar(flow: np.ndarray, unit: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(N, H, W, 2) flow in ``unit`` pixels -> magnitude (N, H, W) float32 px and wheel index (N, H, W) uint16.

    The two things :func:`encode_polar_video` needs, which do not depend on ``max_mag``: prepare
    computes them once per clip (the magnitude also gives the clip's motion) and stores them.
    """
    import cv2

    n, h, w, _ = flow.shape
    f = np.ascontiguousarray(flow, dtype=np.float32).reshape(n * h, w, 2)
    u, v = cv2.extractChannel(f, 0), cv2.extractChannel(f, 1)
    mag, angle = cv2.cartToPolar(u, v)  # angle of (u, v) in [0, 2 pi) = atan2(-v, -u) + pi: the wheel position
    if unit != 1:
        mag *= unit
    angle *= _PER_RAD
    angle += 0.5  # the cast below truncates: this rounds
    return mag.reshape(n, h, w), angle.astype(np.uint16).reshape(n, h, w)


def encode_polar_video(
    mag: np.ndarray,
    index: np.ndarray,
    max_mag: float,
    gamma: float,
    out: np.ndarray,
    unit: float = 1.0,
    wheel: str = DEFAULT_WHEEL,
) -> None:
    """The flow video of :func:`flow_polar`'s (N, H, W) ``mag`` and wheel ``index`` into ``out`` (N + 1, H, W, 3) uint8.

    ``mag`` is in ``unit`` pixels (float, or e.g. uint16 in 1/64 px); ``wheel`` names the colour wheel
    (the index, a direction, is the same for both). ``out`` is C-contiguous (a reused buffer, or a row of
    a memory-mapped split); each channel is one table look-up and two float passes on contiguous
    planes, merged into RGB by OpenCV.
    """
    import cv2

    if not out.flags.c_contiguous:
        raise ValueError("encode_flow_video needs a C-contiguous out array")
    n, h, w = mag.shape
    sat = np.multiply(mag.reshape(n * h, w), unit / max(float(max_mag), 1e-8), dtype=np.float32)
    cv2.min(sat, 1.0, dst=sat)
    if gamma == 0.5:
        cv2.sqrt(sat, dst=sat)
    elif gamma != 1:
        np.power(sat, gamma, out=sat)
    sat = sat.reshape(-1)
    index = index.reshape(-1).astype(np.intp)  # once, not once per channel inside np.take
    fade = _FADE[_check(wheel)]
    planes = np.empty((3, sat.size), np.float32)
    for c in range(3):
        np.take(fade[c], index, out=planes[c], mode="clip")  # intp indices, "clip": no conversion, no buffering
    planes *= sat
    np.subtract(255 + _QUANTISE[wheel], planes, out=planes)  # 255 - sat * (255 - colour), then the cast quantises
    rgb = planes.astype(np.uint8)
    out[0] = 255
    cv2.merge([rgb[c].reshape(n * h, w) for c in range(3)], dst=out[1:].reshape(n * h, w, 3))


def encode_flow_video(
    flow: np.ndarray, max_mag: float, gamma: float, out: np.ndarray, unit: float = 1.0, wheel: str = DEFAULT_WHEEL
) -> None:
    """:func:`flow_to_video` of (N, H, W, 2) ``flow`` in ``unit`` pixels (e.g. int16 in 1/32 px) into ``out``.

    ``out`` is a C-contiguous (N + 1, H, W, 3) uint8 array (a row of a memory-mapped split, say).
    """
    if not out.flags.c_contiguous:
        raise ValueError("encode_flow_video needs a C-contiguous out array")
    encode_polar_video(*flow_polar(flow, unit), max_mag, gamma, out, wheel=wheel)


def video_to_flow(video, max_mag: float | torch.Tensor, gamma: float = DEFAULT_GAMMA, wheel: str = DEFAULT_WHEEL):
    """Decode a flow video drawn on ``wheel`` back to the N flows after its white frame, in pixels.

    - numpy uint8 (..., N + 1, H, W, 3) (as stored)          -> numpy (..., N, H, W, 2) float32
    - torch float (..., N + 1, 3, H, W) in [-1, 1] (a model) -> torch (..., N, 2, H, W)

    The middlebury wheel's uint8 colours were floored: each level is read at its middle (+ 0.5).
    """
    if isinstance(video, np.ndarray):
        levels = video[..., 1:, :, :, :].astype(np.float32)
        if _check(wheel) == "middlebury":
            levels = np.minimum(levels + 0.5, 255)
        rgb = torch.from_numpy(levels / 255.0).movedim(-1, -3)
        return rgb_to_flow(rgb, max_mag, gamma, wheel).movedim(-3, -1).numpy()
    rgb = (video[..., 1:, :, :, :].float() + 1) / 2
    return rgb_to_flow(rgb, max_mag, gamma, wheel)


def flow_to_video_tensor(
    flow: torch.Tensor, max_mag: float | torch.Tensor, gamma: float = DEFAULT_GAMMA, wheel: str = DEFAULT_WHEEL
):
    """(..., N, 2, H, W) flow -> (..., N + 1, 3, H, W) flow video in [-1, 1], white frame first (no rounding)."""
    rgb = flow_to_rgb(flow, max_mag, gamma, wheel) * 2 - 1
    white = torch.ones_like(rgb[..., :1, :, :, :])
    return torch.cat([white, rgb], dim=-4)


def end_point_error(a, b) -> float:
    """Mean end-point error between two (..., 2) numpy flows, in pixels."""
    return float(np.sqrt(((np.asarray(a) - np.asarray(b)) ** 2).sum(-1)).mean())


def moving_mask(
    flow_video: np.ndarray,
    threshold: float,
    max_mag: float,
    gamma: float,
    dilate: int = 1,
    size=None,
    wheel: str = DEFAULT_WHEEL,
) -> np.ndarray:
    """Where a flow video moves: (F-1, h, w) bool, True where |f_{0->i}| >= ``threshold`` pixels, dilated.

    ``flow_video`` (F, H', W', 3) uint8 (white frame first) is decoded with the dataset's ``max_mag`` /
    ``gamma`` / ``wheel``; the mask is resized (nearest) to ``size`` = (h, w) when given, then dilated by ``dilate``
    pixels (what moves drags its edge along). The one definition of "static" that flow-guided
    compositing (:func:`keep_static`) and the plan's flow (``cogrobot.control.planner.Plan``) share.
    """
    import cv2

    mag = np.linalg.norm(video_to_flow(np.asarray(flow_video), max_mag, gamma, wheel), axis=-1)  # (F-1, H', W')
    kernel = np.ones((2 * dilate + 1, 2 * dilate + 1), np.uint8) if dilate > 0 else None
    out = []
    for m in mag:
        moving = (m >= threshold).astype(np.uint8)
        if size is not None and moving.shape != tuple(size):
            moving = cv2.resize(moving, (size[1], size[0]), interpolation=cv2.INTER_NEAREST)
        if kernel is not None:
            moving = cv2.dilate(moving, kernel)
        out.append(moving > 0)
    return np.stack(out)


def static_to_white(
    flow_video: np.ndarray, threshold: float, max_mag: float, gamma: float, wheel: str = DEFAULT_WHEEL
) -> np.ndarray:
    """``flow_video`` (F, H, W, 3) uint8 with the pixels outside :func:`moving_mask` set to white (zero flow): the
    motion a clip composited by :func:`keep_static` shows. ``threshold`` <= 0: a copy."""
    out = np.array(flow_video, copy=True)
    if threshold > 0:
        out[1:][~moving_mask(out, threshold, max_mag, gamma, wheel=wheel)] = 255
    return out


def keep_static(
    frames: np.ndarray,
    flow_video: np.ndarray,
    threshold: float,
    max_mag: float,
    gamma: float,
    dilate: int = 1,
    wheel: str = DEFAULT_WHEEL,
) -> np.ndarray:
    """Flow-guided compositing: the pixels a flow video says stay put are copied from the first frame.

    ``frames`` (F, H, W, 3) uint8 is a generated clip whose frame 0 is (or stands for) the given frame;
    ``flow_video`` (F, H', W', 3) uint8 its flow video f_{0->i} (white frame first). In frame i >= 1 every
    pixel outside :func:`moving_mask` (|f_{0->i}| below ``threshold`` pixels, the moving region dilated
    by ``dilate``) is frame 0's. A video decoder blurs the static background it re-synthesises; the flow
    says where nothing changed, so there the known frame is exact. Returns a new array; ``threshold``
    <= 0: a copy.
    """
    out = np.array(frames, copy=True)
    if threshold <= 0:
        return out
    moving = moving_mask(flow_video, threshold, max_mag, gamma, dilate, size=out.shape[1:3], wheel=wheel)
    out[1:] = np.where(moving[..., None], out[1:], out[:1])
    return out
