"""Value types shared by every stage: the action layout of two arms, an episode and a clip.

Shapes use T = time steps, H, W = image size, D = joint-space dimension.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cogrobot.core.errors import DataError


@dataclass(frozen=True)
class ActionLayout:
    """Where each part of a bimanual action vector lives: left arm, left gripper, right arm, right gripper.

    The paper's actions are joint positions of both arms plus a gripper opening in [0, 1] each.
    """

    left_arm: int
    right_arm: int
    left_gripper: int = 1
    right_gripper: int = 1

    @property
    def dim(self) -> int:
        return self.left_arm + self.left_gripper + self.right_arm + self.right_gripper

    def slices(self) -> dict[str, slice]:
        """Named slices into an action vector, in the layout's order."""
        out, start = {}, 0
        for part in ("left_arm", "left_gripper", "right_arm", "right_gripper"):
            n = getattr(self, part)
            out[part] = slice(start, start + n)
            start += n
        return out

    def split(self, action: np.ndarray) -> dict[str, np.ndarray]:
        """Split (..., dim) into its four named parts."""
        if action.shape[-1] != self.dim:
            raise ValueError(f"action has {action.shape[-1]} values, the layout needs {self.dim}")
        return {k: action[..., s] for k, s in self.slices().items()}

    def join(self, left_arm, left_gripper, right_arm, right_gripper) -> np.ndarray:
        """Inverse of :meth:`split`."""
        lead = np.shape(left_arm)[:-1]
        sizes = (self.left_arm, self.left_gripper, self.right_arm, self.right_gripper)
        parts = [
            np.asarray(p, dtype=np.float32).reshape(*lead, n)
            for p, n in zip((left_arm, left_gripper, right_arm, right_gripper), sizes)
        ]
        return np.concatenate(parts, axis=-1)


@dataclass
class Episode:
    """One demonstration: camera videos, joint positions, commanded actions and one instruction.

    images: camera name -> (T, H, W, 3) uint8; qpos: (T, D) float32; action: (T, D) float32.
    """

    images: dict[str, np.ndarray]
    qpos: np.ndarray
    action: np.ndarray
    instruction: str
    embodiment: str = ""
    fps: float = 30.0
    attrs: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.action.shape[0])

    @property
    def cameras(self) -> list[str]:
        return list(self.images)

    def camera(self, name: str | None = None) -> np.ndarray:
        """Frames of one camera; ``None`` picks the only/first one. Unknown names list the valid ones."""
        if name is None:
            return next(iter(self.images.values()))
        if name not in self.images:
            raise DataError(f"unknown camera '{name}'; valid cameras: {', '.join(self.images) or '(none)'}")
        return self.images[name]

    def validate(self, source: str = "episode") -> None:
        """Raise :class:`DataError` naming ``source`` when lengths, dtypes or values are wrong."""
        if not self.images:
            raise DataError(f"{source}: no camera images")
        t = len(self.action)
        if self.action.ndim != 2 or self.qpos.ndim != 2:
            raise DataError(f"{source}: action and qpos must be (T, D), got {self.action.shape} and {self.qpos.shape}")
        if len(self.qpos) != t:
            raise DataError(f"{source}: qpos has {len(self.qpos)} steps but action has {t}")
        for cam, frames in self.images.items():
            if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
                raise DataError(
                    f"{source}: camera '{cam}' must be (T, H, W, 3) uint8, got {frames.shape} {frames.dtype}"
                )
            if len(frames) != t:
                raise DataError(f"{source}: camera '{cam}' has {len(frames)} frames but action has {t} steps")
        for key, arr in (("action", self.action), ("qpos", self.qpos)):
            if not np.isfinite(arr).all():
                bad = int(np.argwhere(~np.isfinite(arr))[0][0])
                raise DataError(f"{source}: {key} has NaN or infinite values (first at step {bad})")


@dataclass
class Clip:
    """A training sample: frames (F, H, W, 3) uint8, optional flow video of the same shape, text."""

    frames: np.ndarray
    instruction: str
    episode: str = ""
    start: int = 0
    flow_video: np.ndarray | None = None


@dataclass
class CameraGeometry:
    """What one camera sees of the scene's geometry at one step (H, W = its image size).

    depth: (H, W) float32 metres along the optical axis (z of the camera frame, not the distance to
    the camera centre); pixels that show nothing hold the far clipping distance.
    body: (H, W) int16 index of the body each pixel shows (into ``SceneGeometry.body_names``),
    -1 where nothing is drawn (background), -2 where something without a body is drawn (a flex or skin).
    intrinsics: (3, 3) float64 pinhole matrix K; pixel (x, y) centres sit at integer coordinates
    (x right, y down from the top-left pixel), as OpenCV and the flow convention use.
    extrinsics: (4, 4) float64 world-from-camera pose with OpenCV axes (x right, y down, z forward).
    """

    depth: np.ndarray
    body: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray


@dataclass
class SceneGeometry:
    """The geometry a simulator offers for one step: its cameras' views and every body's pose.

    cameras: camera name -> :class:`CameraGeometry`; body_pose: (B, 3, 4) float64 world-from-body
    ``[R | t]`` of all B bodies (body 0 is the static world, identity); body_names: (B,) names.
    """

    cameras: dict[str, CameraGeometry]
    body_pose: np.ndarray
    body_names: tuple[str, ...]


@dataclass
class EpisodeGeometry:
    """The per-step geometry of an episode (or of some of its steps), as stored beside its frames.

    T = steps. depth: camera -> (T, H, W) float (float16 as stored, metres); body: camera -> (T, H, W)
    int16; intrinsics: camera -> (3, 3); extrinsics: camera -> (T, 4, 4); body_pose: (T, B, 3, 4);
    body_names: (B,). ``steps`` (T,) are the episode steps the arrays hold (all: 0..T-1).
    See :class:`CameraGeometry` for the conventions.
    """

    depth: dict[str, np.ndarray]
    body: dict[str, np.ndarray]
    intrinsics: dict[str, np.ndarray]
    extrinsics: dict[str, np.ndarray]
    body_pose: np.ndarray
    body_names: tuple[str, ...]
    steps: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.body_pose.shape[0])

    @property
    def cameras(self) -> list[str]:
        return list(self.depth)

    @classmethod
    def stack(cls, scenes: list[SceneGeometry]) -> EpisodeGeometry:
        """Stack one :class:`SceneGeometry` per step (all with the same cameras and bodies)."""
        if not scenes:
            raise ValueError("no steps to stack")
        cams = list(scenes[0].cameras)
        return cls(
            depth={c: np.stack([s.cameras[c].depth for s in scenes]) for c in cams},
            body={c: np.stack([s.cameras[c].body for s in scenes]) for c in cams},
            intrinsics={c: np.asarray(scenes[0].cameras[c].intrinsics, np.float64) for c in cams},
            extrinsics={c: np.stack([s.cameras[c].extrinsics for s in scenes]) for c in cams},
            body_pose=np.stack([s.body_pose for s in scenes]),
            body_names=tuple(scenes[0].body_names),
            steps=np.arange(len(scenes)),
        )

    def validate(self, length: int | None = None, source: str = "geometry") -> None:
        """Raise :class:`DataError` naming ``source`` when shapes disagree (or with ``length`` steps)."""
        t = len(self)
        if self.body_pose.ndim != 4 or self.body_pose.shape[2:] != (3, 4):
            raise DataError(f"{source}: body_pose must be (T, B, 3, 4), got {self.body_pose.shape}")
        if self.body_pose.shape[1] != len(self.body_names):
            raise DataError(f"{source}: {self.body_pose.shape[1]} body poses but {len(self.body_names)} body names")
        if length is not None and t != length:
            raise DataError(f"{source}: geometry has {t} steps but the episode has {length}")
        for cam in self.depth:
            d, b, e = self.depth[cam], self.body.get(cam), self.extrinsics.get(cam)
            if b is None or e is None or cam not in self.intrinsics:
                raise DataError(f"{source}: camera '{cam}' lacks body ids, intrinsics or extrinsics")
            if d.ndim != 3 or b.shape != d.shape or len(d) != t:
                raise DataError(
                    f"{source}: camera '{cam}' depth {d.shape} and body ids {b.shape} must both be (T={t}, H, W)"
                )
            if e.shape != (t, 4, 4) or np.shape(self.intrinsics[cam]) != (3, 3):
                raise DataError(f"{source}: camera '{cam}' extrinsics must be (T, 4, 4) and intrinsics (3, 3)")
