"""Exact optical flow f_{0->i} from recorded scene geometry, instead of estimating it from pixels.

For every pixel (x, y) of frame 0 with depth z and body b (from :mod:`cogrobot.data.geometry`):

1. back-project: X_c0 = z K0^-1 (x, y, 1) in camera 0's frame (OpenCV axes);
2. to the world with camera 0's pose, then into body b's frame at step 0 (``body_pose[0, b]^-1``);
3. move with the body: to the world with ``body_pose[i, b]``, into camera i's frame;
4. project with K_i: (x_i, y_i); the flow is (x_i - x, y_i - y) in pixels (``dst[y+v, x+u] ~ src[y, x]``).

Steps 1-3 are one 4x4 matrix per (target, body), applied to every pixel of that body for all
targets at once. Pixels that show nothing (body -1) move with the static world (body 0), which
is exact for a static camera. A pixel is flagged

- ``out_of_view`` when its point is behind camera i or projects outside frame i;
- ``occluded`` when its point is farther from camera i than every one of the four frame-i pixels
  around its projection by more than ``tol_abs + tol_rel * z`` (a point on a visible surface
  lies within the depths of its four neighbouring samples; only a closer surface in front puts
  it behind all four; a point within 0.01 px of a pixel centre is compared with that pixel
  alone); only when frame i's depth is given;
- ``unknown`` when frame 0 drew something without a body there (body -2).

``valid`` is none of these. The flow of flagged pixels is still the geometric motion of their
surface point (where it went, seen or not), which is a usable training target; masks say where
an image-based estimator can be compared with it.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

#: Default occlusion tolerance: 3 mm plus 0.5% of the depth (float16 depth is exact to 0.05%).
TOL_ABS, TOL_REL = 0.003, 0.005


@dataclass
class ExactFlow:
    """flow (N, H, W, 2) float32 pixels; valid, out_of_view, occluded (N, H, W) bool; unknown (H, W) bool."""

    flow: np.ndarray
    valid: np.ndarray
    out_of_view: np.ndarray
    occluded: np.ndarray
    unknown: np.ndarray


def _inverse(pose: np.ndarray) -> np.ndarray:
    """(..., 3, 4) or (..., 4, 4) rigid transforms -> (..., 4, 4) inverses."""
    r, t = pose[..., :3, :3], pose[..., :3, 3]
    out = np.zeros((*pose.shape[:-2], 4, 4))
    rt = np.swapaxes(r, -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, t)
    out[..., 3, 3] = 1
    return out


def _homogeneous(pose: np.ndarray) -> np.ndarray:
    out = np.zeros((*pose.shape[:-2], 4, 4))
    out[..., :3, :] = pose[..., :3, :]
    out[..., 3, 3] = 1
    return out


def _around(c: np.ndarray, size: int, eps: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """The two sample indices around coordinate ``c`` (pixel centres at integers), clipped to the image.

    A neighbour whose bilinear weight is under ``eps`` is replaced by the other one, so a point on
    (or within ``eps`` of) a pixel centre is compared with that pixel alone, whichever side of the
    centre rounding put it.
    """
    lo = np.floor(c)
    frac = c - lo
    lo = lo.astype(np.int64)
    a = np.where(frac > 1 - eps, lo + 1, lo)
    b = np.where(frac < eps, lo, lo + 1)
    return np.clip(a, 0, size - 1), np.clip(b, 0, size - 1)


def exact_flow(
    depth0: np.ndarray,
    body0: np.ndarray,
    intrinsics0: np.ndarray,
    camera0: np.ndarray,
    pose0: np.ndarray,
    poses: np.ndarray,
    cameras: np.ndarray,
    intrinsics: np.ndarray | None = None,
    depths: np.ndarray | None = None,
    tol_abs: float = TOL_ABS,
    tol_rel: float = TOL_REL,
) -> ExactFlow:
    """Flow from frame 0 to N target frames from the scene geometry.

    depth0 (H, W) metres along the optical axis and body0 (H, W) int body ids of frame 0;
    intrinsics0 (3, 3); camera0 (4, 4) world-from-camera (OpenCV axes); pose0 (B, 3, 4)
    world-from-body at frame 0; poses (N, B, 3, 4) and cameras (N, 4, 4) at the targets;
    intrinsics (N, 3, 3) or (3, 3) of the targets (None: intrinsics0); depths (N, H, W) of the
    targets for the occlusion test (None: nothing is flagged occluded). Output images have the
    size of frame 0's; the targets' depth may have another size (their intrinsics say how).
    """
    depth0 = np.asarray(depth0, np.float64)
    body0 = np.asarray(body0)
    h, w = depth0.shape
    poses = np.asarray(poses, np.float64)
    n, nb = poses.shape[:2]
    if body0.shape != (h, w) or np.shape(pose0) != (nb, 3, 4) or np.shape(cameras) != (n, 4, 4):
        raise ValueError(
            f"exact_flow: depth0 {depth0.shape}, body0 {body0.shape}, pose0 {np.shape(pose0)}, poses {poses.shape}, "
            f"cameras {np.shape(cameras)} do not fit (H, W), (H, W), (B, 3, 4), (N, B, 3, 4), (N, 4, 4)"
        )
    ks = np.broadcast_to(np.asarray(intrinsics0 if intrinsics is None else intrinsics, np.float64), (n, 3, 3))
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    k0 = np.asarray(intrinsics0, np.float64)
    # camera-0 coordinates of every pixel's surface point (pinhole without skew)
    x0 = (xs - k0[0, 2]) / k0[0, 0] * depth0
    y0 = (ys - k0[1, 2]) / k0[1, 1] * depth0
    pts = np.stack([x0, y0, depth0], -1).reshape(-1, 3)
    body = body0.reshape(-1).astype(np.int64)
    unknown = body < -1
    body = np.where(body < 0, 0, body)  # background moves with the static world
    if body.max(initial=0) >= nb:
        raise ValueError(f"exact_flow: body id {body.max()} but only {nb} body poses")
    # camera-i-from-camera-0 per (target, body): inv(C_i) P_i[b] inv(P_0[b]) C_0
    used, inverse = np.unique(body, return_inverse=True)
    m = (
        _inverse(np.asarray(cameras, np.float64))[:, None]
        @ _homogeneous(poses[:, used])
        @ _inverse(np.asarray(pose0, np.float64)[used])[None]
        @ _homogeneous(np.asarray(camera0, np.float64))[None, None]
    )  # (N, U, 4, 4)
    # pixels grouped by body (one sort), each group moved by its (N, 3, 4) matrices in float32
    order = np.argsort(inverse, kind="stable")
    bounds = np.searchsorted(inverse[order], np.arange(len(used) + 1))
    grouped = pts[order].astype(np.float32)
    cam_sorted = np.empty((n, h * w, 3), np.float32)
    rot = np.swapaxes(m[:, :, :3, :3], -1, -2).astype(np.float32)  # (N, U, 3, 3), transposed for row vectors
    shift = m[:, :, None, :3, 3].astype(np.float32)  # (N, U, 1, 3)
    for j in range(len(used)):
        a, b = bounds[j], bounds[j + 1]
        np.add(np.matmul(grouped[a:b], rot[:, j]), shift[:, j], out=cam_sorted[:, a:b])
    cam = np.empty_like(cam_sorted)
    cam[:, order] = cam_sorted
    z = cam[..., 2]
    safe = np.where(z > 1e-9, z, 1.0)
    u = ks[:, 0, 0, None] * cam[..., 0] / safe + ks[:, 0, 2, None]
    v = ks[:, 1, 1, None] * cam[..., 1] / safe + ks[:, 1, 2, None]
    flow = np.stack([u - xs.reshape(-1), v - ys.reshape(-1)], -1).astype(np.float32)
    hi, wi = (h, w) if depths is None else np.shape(depths)[1:]
    out_of_view = (z <= 1e-9) | (u < -0.5) | (u >= wi - 0.5) | (v < -0.5) | (v >= hi - 0.5)
    occluded = np.zeros_like(out_of_view)
    if depths is not None:
        d = np.asarray(depths, np.float32)
        x_lo, x_hi = _around(u, wi)
        y_lo, y_hi = _around(v, hi)
        flat = d.reshape(-1)
        base = (np.arange(n) * (hi * wi))[:, None]
        far = np.maximum.reduce([flat[base + yy * wi + xx] for yy in (y_lo, y_hi) for xx in (x_lo, x_hi)])
        occluded = ~out_of_view & (z > far + tol_abs + tol_rel * z)
    unknown_all = np.broadcast_to(unknown, out_of_view.shape)
    valid = ~(out_of_view | occluded | unknown_all)
    shape = (n, h, w)
    return ExactFlow(
        flow=flow.reshape(*shape, 2),
        valid=valid.reshape(shape),
        out_of_view=out_of_view.reshape(shape),
        occluded=occluded.reshape(shape),
        unknown=unknown.reshape(h, w),
    )


def geometry_flow(geometry, camera: str | None = None, **tolerances) -> ExactFlow:
    """:func:`exact_flow` from an :class:`~cogrobot.core.types.EpisodeGeometry`: step 0 of it to each later one.

    ``geometry`` holds F steps (e.g. :func:`~cogrobot.data.geometry.read_geometry` at a clip's
    indices); the result has F - 1 targets.
    """
    cam = camera or geometry.cameras[0]
    depth, k, ext, pose = geometry.depth[cam], geometry.intrinsics[cam], geometry.extrinsics[cam], geometry.body_pose
    return exact_flow(
        depth[0], geometry.body[cam][0], k, ext[0], pose[0], pose[1:], ext[1:], k, depth[1:], **tolerances
    )


def resize_flow(
    flow: np.ndarray, valid: np.ndarray, size: int, min_valid: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """(N, H, W, 2) flow and (N, H, W) mask at render size -> (N, size, size, 2), (N, size, size).

    The same centre crop to a square as :func:`cogrobot.data.clips.resize_frames`, then an area
    average (downscaling; bilinear upscaling) of the flow over the valid pixels only, scaled by
    size / side (flow is in pixels of the image it lives in). A prepared pixel is valid when at
    least ``min_valid`` of the render pixels it averages are; the others keep the average of all.
    """
    import cv2

    n, h, w, _ = flow.shape
    side = min(h, w)
    y0, x0 = (h - side) // 2, (w - side) // 2
    f = flow[:, y0 : y0 + side, x0 : x0 + side].astype(np.float32)
    m = valid[:, y0 : y0 + side, x0 : x0 + side]
    if side == size:
        return np.ascontiguousarray(f), np.ascontiguousarray(m)
    interp = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
    out_f = np.empty((n, size, size, 2), np.float32)
    out_m = np.empty((n, size, size), bool)
    for i in range(n):
        mi = m[i].astype(np.float32)
        num = cv2.resize(f[i] * mi[..., None], (size, size), interpolation=interp)
        frac = cv2.resize(mi, (size, size), interpolation=interp)
        every = cv2.resize(f[i], (size, size), interpolation=interp)
        mean = np.where(frac[..., None] > 1e-6, num / np.maximum(frac, 1e-6)[..., None], every)
        out_f[i] = mean * (size / side)
        out_m[i] = frac >= min_valid - 1e-6
    return out_f, out_m


def clips_exact_flow(
    path: str | os.PathLike,
    camera: str | None,
    clips: Iterable[np.ndarray],
    size: int,
    min_valid: float = 0.5,
    **tolerances,
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """For each clip's (F,) episode steps: its (F-1, size, size, 2) exact flow and (F-1, size, size) mask.

    What the prepare stage calls in place of a FlowEstimator for one episode file: the geometry
    of every step any clip uses is read once; each clip's flow is computed at render size and
    resized like the frames (:func:`resize_flow`).
    """
    from cogrobot.data.geometry import read_geometry

    clips = [np.asarray(c, np.int64) for c in clips]
    if not clips:
        return
    steps = np.unique(np.concatenate(clips))
    geo = read_geometry(path, camera, steps)
    cam = geo.cameras[0]
    where = {int(s): i for i, s in enumerate(steps)}
    depth, body, ext, pose = geo.depth[cam], geo.body[cam], geo.extrinsics[cam], geo.body_pose
    k = geo.intrinsics[cam]
    for idx in clips:
        rows = np.array([where[int(s)] for s in idx])
        r0, rest = rows[0], rows[1:]
        ex = exact_flow(depth[r0], body[r0], k, ext[r0], pose[r0], pose[rest], ext[rest], k, depth[rest], **tolerances)
        yield resize_flow(ex.flow, ex.valid, size, min_valid)


def clip_exact_flow(
    path: str | os.PathLike, camera: str | None, indices: np.ndarray, size: int, **kwargs
) -> tuple[np.ndarray, np.ndarray]:
    """One clip's exact flow (F-1, size, size, 2) and mask (F-1, size, size); see :func:`clips_exact_flow`."""
    return next(clips_exact_flow(path, camera, [indices], size, **kwargs))
