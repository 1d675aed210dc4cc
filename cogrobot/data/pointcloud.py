"""Point-cloud observations (DP3's input): depth + camera -> world points, cropped, farthest-point sampled.

One module makes the clouds of training data (every step of an episode, once, when the policy
dataset loads) and of closed-loop control (the simulator's current depth image), so both see
identically made points. Shapes (T steps, H, W = the camera's image size, N = ``num_points``,
C = 3 for xyz or 6 for xyz + rgb)::

    depth       (T, H, W) float   metres along the optical axis (z of the camera frame)
    intrinsics  (3, 3)            pinhole K, pixel centres at integer coordinates
    extrinsics  (T, 4, 4)         world-from-camera, OpenCV axes (x right, y down, z forward)
    rgb         (T, H, W, 3) uint8, the camera's frames (only with ``color``)
    -> clouds   (T, N, C) float32 world metres [, rgb in [0, 1]]

These are the conventions of :class:`cogrobot.core.types.CameraGeometry` and of the episode layout
(:mod:`cogrobot.data.geometry`); the world frame is the scene's (the ALOHA table frame, robosuite's
world). A pixel becomes a point when it lies inside the workspace box (``x_min, y_min, z_min,
x_max, y_max, z_max``); background pixels (the far clipping distance) and NaN depths never do.
Farthest-point sampling then picks N of them, starting from a point drawn from
``numpy.random.default_rng((seed, step))``, so a cloud is a function of (depth, camera, seed, step)
only. It runs over a batch of steps at once (one vectorised numpy update of every step's distances
per picked point). With fewer than N points in the box, points repeat; with none the step is an error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: The ALOHA scene's table and the space above it (world metres: the table top is z = 0, so the
#: table itself is cropped away and the cloud holds the arms and objects), as DP3 crops its scenes.
DEFAULT_WORKSPACE = (-0.6, 0.2, 0.01, 0.6, 1.0, 0.8)
STEPS_PER_BATCH = 64  # steps sampled together


@dataclass(frozen=True)
class PointCloudSpec:
    """How clouds are made: N points, the workspace box (x_min, y_min, z_min, x_max, y_max, z_max), colour."""

    num_points: int = 512
    workspace: tuple[float, ...] = DEFAULT_WORKSPACE
    color: bool = False

    def __post_init__(self):
        if self.num_points < 1:
            raise ValueError(f"num_points must be >= 1, got {self.num_points}")
        box = tuple(float(v) for v in self.workspace)
        if len(box) != 6 or not all(lo < hi for lo, hi in zip(box[:3], box[3:])):
            raise ValueError(f"workspace must be [x_min, y_min, z_min, x_max, y_max, z_max] with min < max, got {box}")
        object.__setattr__(self, "workspace", box)

    @property
    def channels(self) -> int:
        """C: 3 (xyz) or 6 (xyz + rgb)."""
        return 6 if self.color else 3


def back_project(depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """(T, H, W) depth, (3, 3) K, (T, 4, 4) world-from-camera -> (T, H*W, 3) float32 world points, row-major pixels."""
    depth = np.asarray(depth, dtype=np.float32)
    t, h, w = depth.shape
    k = np.asarray(intrinsics, dtype=np.float64)
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones((h, w))], -1).reshape(-1, 3)
    cam = depth.reshape(t, -1, 1) * rays.astype(np.float32)  # (T, HW, 3) camera frame
    e = np.asarray(extrinsics, dtype=np.float32)
    return np.einsum("tij,tpj->tpi", e[:, :3, :3], cam) + e[:, None, :3, 3]


def farthest_point_sample(points: np.ndarray, count: np.ndarray, n: int, starts: np.ndarray) -> np.ndarray:
    """Indices (B, n) of ``n`` farthest points of each row of ``points`` (B, M, 3) float32, of which the first
    ``count`` (B,) are real (the rest is padding, never picked if finite); each row starts at ``starts`` (B,).

    Exact farthest-point sampling: each pick is the point whose squared distance to its nearest earlier pick
    is largest (the first such point on a tie). Once a row's real points are all picked, its distances are 0
    and it repeats its first real point. Each of the n updates is six numpy operations, in place on arrays
    allocated once, with the coordinates held apart: the float32 squared distance to the newest pick, summed
    x + y + z, the running minimum and its argmax (about 4x less CPU for one 64 x 64 step than the torch loop
    it replaced, whose fused multiply-add can break near-ties the other way: benchmarks/bench_pointcloud.py).
    """
    b, m, _ = points.shape
    xyz = np.ascontiguousarray(np.moveaxis(points, 2, 0), dtype=np.float32)  # (3, B, M)
    dist = np.full((b, m), np.inf, np.float32)  # each point's squared distance to its nearest pick
    dist[np.arange(m)[None, :] >= np.asarray(count)[:, None]] = -1.0  # padding: below any real distance
    picked = np.empty((n, b), np.int64)
    diff, d, rows = np.empty((3, b, m), np.float32), np.empty((b, m), np.float32), np.arange(b)
    current = np.asarray(starts, np.int64)
    for i in range(n):
        picked[i] = current
        np.subtract(xyz, xyz[:, rows, current, None], out=diff)  # (3, B, M) minus each row's newest pick
        np.square(diff, out=diff)
        np.add(diff[0], diff[1], out=d)
        np.add(d, diff[2], out=d)  # d: squared distance to the newest pick
        np.minimum(dist, d, out=dist)
        current = dist.argmax(1)
    return picked.T


def point_clouds(
    depth: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    spec: PointCloudSpec,
    rgb: np.ndarray | None = None,
    *,
    seed: int = 0,
    steps: np.ndarray | None = None,
    source: str = "depth",
) -> np.ndarray:
    """(T, H, W) depth, K, (T, 4, 4) extrinsics [, (T, H, W, 3) uint8 rgb] -> (T, N, C) float32 clouds.

    ``steps`` (T,) are the episode steps the rows show (default 0..T-1): the start of the sampling of
    row t is drawn from ``(seed, steps[t])``. ``rgb`` is needed when ``spec.color``. A step without
    any point in the workspace raises :class:`ValueError` naming ``source``.
    """
    depth = np.asarray(depth)
    if depth.ndim != 3:
        raise ValueError(f"{source}: depth must be (T, H, W), got {depth.shape}")
    t, h, w = depth.shape
    if np.shape(intrinsics) != (3, 3) or np.shape(extrinsics) != (t, 4, 4):
        raise ValueError(
            f"{source}: intrinsics must be (3, 3) and extrinsics ({t}, 4, 4), "
            f"got {np.shape(intrinsics)} and {np.shape(extrinsics)}"
        )
    if spec.color and (rgb is None or np.shape(rgb) != (t, h, w, 3)):
        raise ValueError(f"{source}: colour points need rgb frames ({t}, {h}, {w}, 3), got {np.shape(rgb)}")
    steps = np.arange(t) if steps is None else np.asarray(steps, dtype=np.int64)
    extrinsics, parts = np.asarray(extrinsics), []
    for lo in range(0, t, STEPS_PER_BATCH):  # bounded memory: (64, H*W, 3) world points at a time
        hi = min(t, lo + STEPS_PER_BATCH)
        colour = np.asarray(rgb[lo:hi]).reshape(hi - lo, h * w, 3) if spec.color else None
        parts.append(_clouds(depth[lo:hi], intrinsics, extrinsics[lo:hi], spec, colour, seed, steps[lo:hi], source))
    return np.concatenate(parts)


def _clouds(depth, intrinsics, extrinsics, spec, rgb, seed, steps, source) -> np.ndarray:
    """:func:`point_clouds` of a few steps; ``rgb`` (T, H*W, 3) or None."""
    world = back_project(depth, intrinsics, extrinsics)  # (T, HW, 3)
    box = np.asarray(spec.workspace, dtype=np.float32)
    inside = np.all((world >= box[:3]) & (world <= box[3:]), axis=-1)  # (T, HW); NaN compares False
    count = inside.sum(1)
    if (count == 0).any():
        empty = int(np.argmax(count == 0))
        raise ValueError(
            f"{source}: step {int(steps[empty])}: no depth point inside the workspace box {list(spec.workspace)} "
            "(x_min, y_min, z_min, x_max, y_max, z_max; world metres): widen it"
        )
    # Real points first in each row (stable: pixel order kept), padded to the largest count.
    order = np.argsort(~inside, axis=1, kind="stable")[:, : int(count.max())]  # (T, M) pixel indices
    pts = np.take_along_axis(world, order[..., None], axis=1)  # (T, M, 3)
    pts[np.arange(pts.shape[1]) >= count[:, None]] = 0.0  # padding (pixels outside the box, NaN ones too): finite
    starts = np.array([np.random.default_rng((seed, int(s))).integers(c) for s, c in zip(steps, count)])
    idx = farthest_point_sample(pts, count, spec.num_points, starts)  # (T, N) into the compacted rows
    pixels = np.take_along_axis(order, idx, axis=1)  # (T, N) pixel indices
    out = np.take_along_axis(world, pixels[..., None], axis=1)  # (T, N, 3)
    if rgb is not None:
        colours = np.take_along_axis(rgb, pixels[..., None], axis=1)
        out = np.concatenate([out, colours.astype(np.float32) / 255.0], axis=-1)
    return np.ascontiguousarray(out, dtype=np.float32)


def point_cloud(depth, intrinsics, extrinsics, spec: PointCloudSpec, rgb=None, *, seed: int = 0, step: int = 0):
    """One step: (H, W) depth, K, (4, 4) extrinsics [, (H, W, 3) rgb] -> (N, C) float32 (see :func:`point_clouds`)."""
    return point_clouds(
        np.asarray(depth)[None],
        intrinsics,
        np.asarray(extrinsics)[None],
        spec,
        None if rgb is None else np.asarray(rgb)[None],
        seed=seed,
        steps=np.array([step]),
        source="observation",
    )[0]
