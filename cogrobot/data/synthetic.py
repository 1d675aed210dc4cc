"""Synthetic episodes with known motion (moving coloured shapes), for tests, examples and benchmarks.

A square moves with a constant velocity (vx, vy) pixels per step over a smooth background, so the
true flow of the square between step 0 and step t is (vx * t, vy * t).
"""

from __future__ import annotations

import numpy as np

from cogrobot.core.types import Episode


def moving_square_frames(
    steps: int, size: int = 64, velocity=(1.0, 0.5), square: int | None = None, seed: int = 0, color=(230, 40, 40)
) -> np.ndarray:
    """(steps, size, size, 3) uint8 frames of a textured square (default size/5) moving by ``velocity`` px a step.

    The square wraps around inside the image, so long episodes keep moving.
    """
    rng = np.random.default_rng(seed)
    square = square or max(2, size // 5)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    bg = np.stack([40 + 30 * np.sin(xx / 7), 60 + 30 * np.cos(yy / 9), 90 + 20 * np.sin((xx + yy) / 11)], -1)
    texture = rng.integers(-40, 40, (square, square, 3))
    frames = np.empty((steps, size, size, 3), dtype=np.uint8)
    x0, y0 = size / 4 % (size - square), size / 4 % (size - square)
    for t in range(steps):
        img = bg.copy()
        x, y = int(round(x0 + velocity[0] * t)) % (size - square), int(round(y0 + velocity[1] * t)) % (size - square)
        img[y : y + square, x : x + square] = np.clip(np.asarray(color) + texture, 0, 255)
        frames[t] = img
    return frames


def synthetic_episode(
    steps: int = 40,
    size: int = 64,
    velocity=(1.0, 0.5),
    seed: int = 0,
    dim: int = 14,
    instruction: str = "move the red block",
    cameras=("top",),
) -> Episode:
    """An Episode whose cameras show a moving square and whose qpos/action are smooth random walks."""
    rng = np.random.default_rng(seed)
    qpos = np.cumsum(rng.normal(0, 0.01, (steps, dim)), axis=0).astype(np.float32)
    images = {cam: moving_square_frames(steps, size, velocity, seed=seed + i) for i, cam in enumerate(cameras)}
    return Episode(
        images=images,
        qpos=qpos,
        action=np.roll(qpos, -1, axis=0),
        instruction=instruction,
        embodiment="aloha",
        fps=50.0,
    )


def synthetic_geometry(steps: int = 6, size: int = 16, seed: int = 0, camera: str = "top"):
    """Stored geometry with known motion: a world plane 1.5 m away and body 1, a square 1.2 m away, moving
    right 0.02 m a step (f = 15 px, so ``15 * 0.02 * t / 1.2`` px at step t), seen by a fixed camera."""
    from cogrobot.core.types import EpisodeGeometry

    rng = np.random.default_rng(seed)
    f = 15.0
    k = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1]])
    body = np.zeros((steps, size, size), np.int16)
    depth = np.full((steps, size, size), 1.5, np.float32)
    pose = np.tile(np.eye(3, 4), (steps, 2, 1, 1))
    for t in range(steps):
        x0 = 4 + int(round(f * 0.02 * t / 1.2))
        body[t, 4:10, x0 : x0 + 5] = 1
        depth[t][body[t] == 1] = 1.2
        pose[t, 1, 0, 3] = 0.02 * t
    depth += rng.uniform(0, 1e-4, depth.shape).astype(np.float32)
    return EpisodeGeometry(
        depth={camera: depth},
        body={camera: body},
        intrinsics={camera: k},
        extrinsics={camera: np.tile(np.eye(4), (steps, 1, 1))},
        body_pose=pose,
        body_names=("world", "cube"),
    )
