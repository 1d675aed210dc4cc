"""Scene geometry stored beside an episode's frames: depth, body ids, body poses and cameras.

What a simulator demonstration records for exact optical flow (:mod:`cogrobot.data.exact_flow`)
and for depth / point-cloud observations. Layout, in the same HDF5 file as the episode
(T = steps, H, W = the camera's image size, B = bodies)::

    /observations/depth/<camera>               (T, H, W) float16  metres along the optical axis
    /observations/cameras/<camera>/intrinsics  (3, 3)    float64  K, pixel centres at integer coordinates
    /observations/cameras/<camera>/extrinsics  (T, 4, 4) float32  world-from-camera, OpenCV axes
    /geometry/segmentation/<camera>            (T, H, W) int16    body index per pixel, -1 background
    /geometry/body_pose                        (T, B, 3, 4) float32  world-from-body [R | t]
    /geometry/body_names                       (B,)      str
    attrs of /geometry: version (1), source (e.g. "mujoco")

Depth is float16: relative precision 2^-11 (0.5 mm at 1 m), which moves a back-projected point
by far less than a hundredth of a pixel at these image sizes, for half the bytes of float32;
pixels that show nothing hold the far clipping distance (up to a few hundred metres, inside
float16's range). What a real robot could also record (depth, calibrated cameras) lives under
``observations/``; what only a simulator knows (which body a pixel shows, every body's pose)
under ``geometry/``. Image-sized arrays are gzip-compressed in chunks of 8 steps (HDF5's byte
shuffle filter makes these arrays larger, so it is off).

Episodes without these keys load as before (:func:`has_geometry` says whether a file has them;
:func:`read_depth` reads the depth and camera keys alone, for point clouds);
:func:`read_episode` ignores them, and LeRobot export and the importers carry the RGB episode only.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cogrobot.core.errors import DataError
from cogrobot.core.types import Episode, EpisodeGeometry
from cogrobot.io import atomic_path

VERSION = 1
#: Steps per chunk of the image-sized arrays: a chunk per frame costs about 1 KB of index and gzip
#: overhead per step at 64 px (as much as the data); prepare reads every second step anyway.
STEPS_PER_CHUNK = 8
DEPTH, CAMERAS, SEGMENTATION = "observations/depth", "observations/cameras", "geometry/segmentation"
POSE, NAMES = "geometry/body_pose", "geometry/body_names"
#: What to do about an episode without these keys.
RECORD_HINT = "record the demonstrations with `cogrobot sim demos --geometry`"


def write_geometry(f, geometry: EpisodeGeometry, compression: int = 4, source: str = "mujoco") -> None:
    """Add ``geometry``'s keys to the open, writable h5py file ``f`` (which holds its episode)."""
    import h5py

    comp = {"compression": "gzip", "compression_opts": compression} if compression else {}
    t, b = geometry.body_pose.shape[:2]
    for cam in geometry.cameras:
        depth, body = geometry.depth[cam], geometry.body[cam]
        _, h, w = depth.shape
        chunks = (min(t, STEPS_PER_CHUNK), h, w)
        f.create_dataset(f"{DEPTH}/{cam}", data=depth.astype(np.float16), chunks=chunks, **comp)
        f.create_dataset(f"{SEGMENTATION}/{cam}", data=body.astype(np.int16), chunks=chunks, **comp)
        f.create_dataset(f"{CAMERAS}/{cam}/intrinsics", data=np.asarray(geometry.intrinsics[cam], np.float64))
        f.create_dataset(f"{CAMERAS}/{cam}/extrinsics", data=geometry.extrinsics[cam].astype(np.float32), **comp)
    f.create_dataset(POSE, data=geometry.body_pose.astype(np.float32), chunks=(min(t, 64), b, 3, 4), **comp)
    f.create_dataset(NAMES, data=list(geometry.body_names), dtype=h5py.string_dtype())
    f["geometry"].attrs["version"] = VERSION
    f["geometry"].attrs["source"] = source


def write_episode_with_geometry(
    path: str | os.PathLike, episode: Episode, geometry: EpisodeGeometry | None, compression: int = 4
) -> None:
    """:func:`~cogrobot.data.episodes.write_episode` plus the geometry keys, in one atomic write."""
    import h5py

    from cogrobot.data.episodes import write_episode

    if geometry is None:
        write_episode(path, episode, compression)
        return
    geometry.validate(len(episode), str(path))
    for cam in geometry.cameras:
        if cam in episode.images and geometry.depth[cam].shape[1:] != episode.images[cam].shape[1:3]:
            raise DataError(f"{path}: camera '{cam}' depth and images differ in size")
    with atomic_path(path) as tmp:
        write_episode(tmp, episode, compression)
        with h5py.File(tmp, "a") as f:
            write_geometry(f, geometry, compression)


def has_geometry(path: str | os.PathLike, camera: str | None = None) -> bool:
    """Whether the episode file holds the geometry keys (for ``camera``, or for any camera)."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            if POSE not in f or DEPTH not in f:
                return False
            return camera in f[DEPTH] if camera else len(f[DEPTH]) > 0
    except OSError as exc:
        raise DataError(f"{path}: not a readable HDF5 file: {exc}") from None


def require_geometry(path: str | os.PathLike, camera: str, who: str) -> None:
    """A one-line DataError when ``path`` holds no geometry for ``camera`` (``who`` needs it, e.g. flow 'exact')."""
    if has_geometry(path, camera):
        return
    cams = geometry_cameras(path) if has_geometry(path) else []
    which = f" for camera '{camera}' (cameras with geometry: {', '.join(cams)})" if cams else ""
    raise DataError(f"{path}: {who} needs the scene geometry{which}; {RECORD_HINT}")


def geometry_cameras(path: str | os.PathLike) -> list[str]:
    """Cameras with stored geometry, in file order ([] for an episode without it)."""
    import h5py

    with h5py.File(path, "r") as f:
        return list(f[DEPTH]) if DEPTH in f and POSE in f else []


def read_geometry(
    path: str | os.PathLike, camera: str | None = None, steps: np.ndarray | None = None
) -> EpisodeGeometry:
    """Read the stored geometry of one camera (None: the first) at ``steps`` (None: every step).

    ``steps`` need not be sorted or unique; the arrays follow its order. Depth stays float16.
    Raises :class:`DataError` naming the file when the keys are missing or the shapes disagree.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: episode file not found")
    try:
        with h5py.File(path, "r") as f:
            cams = list(f[DEPTH]) if DEPTH in f and POSE in f else []
            if not cams:
                raise DataError(
                    f"{path}: no scene geometry (record it with `cogrobot sim demos --geometry`); "
                    "exact flow needs depth, body ids and poses"
                )
            cam = camera or cams[0]
            if cam not in cams:
                raise DataError(f"{path}: no geometry for camera '{cam}'; cameras with geometry: {', '.join(cams)}")
            pose = f[POSE]
            t = len(pose)
            if steps is None:
                want = np.arange(t)
            else:
                want = np.asarray(steps, dtype=np.int64).reshape(-1)
                if want.size and (want.min() < 0 or want.max() >= t):
                    raise DataError(f"{path}: steps {want.min()}..{want.max()} outside the episode's {t} steps")
            uniq, inv = np.unique(want, return_inverse=True)

            def rows(ds):
                if len(ds) != t:
                    raise DataError(f"{path}: '{ds.name}' has {len(ds)} steps, body_pose {t}")
                if steps is None:
                    return ds[()]
                return ds[uniq][inv] if uniq.size else ds[:0]

            geo = EpisodeGeometry(
                depth={cam: rows(f[f"{DEPTH}/{cam}"])},
                body={cam: rows(f[f"{SEGMENTATION}/{cam}"])},
                intrinsics={cam: np.asarray(f[f"{CAMERAS}/{cam}/intrinsics"][()], np.float64)},
                extrinsics={cam: np.asarray(rows(f[f"{CAMERAS}/{cam}/extrinsics"]), np.float64)},
                body_pose=np.asarray(rows(pose), np.float64),
                body_names=tuple(n.decode() if isinstance(n, bytes) else str(n) for n in f[NAMES][()]),
                steps=want,
            )
    except (OSError, KeyError, ValueError) as exc:
        raise DataError(f"{path}: corrupt or incomplete geometry: {' '.join(str(exc).split())[:200]}") from None
    geo.validate(source=str(path))
    return geo


def read_depth(path: str | os.PathLike, camera: str | None = None, who: str = "point clouds"):
    """(depth (T, H, W) float32, intrinsics (3, 3), extrinsics (T, 4, 4)) of ``camera`` (None: the first with depth).

    Reads only the depth and camera keys. An episode without them is a one-line :class:`DataError`
    naming the file and saying how to record them (``who`` says what needs them).
    """
    import h5py

    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            cams = list(f[DEPTH]) if DEPTH in f else []
            if not cams:
                raise DataError(f"{path}: no depth images ({who} need depth and camera poses); {RECORD_HINT}")
            cam = camera or cams[0]
            if cam not in cams:
                raise DataError(
                    f"{path}: no depth for camera '{cam}' ({who}); cameras with depth: {', '.join(cams)}; {RECORD_HINT}"
                )
            depth = np.asarray(f[f"{DEPTH}/{cam}"][()], dtype=np.float32)
            k = np.asarray(f[f"{CAMERAS}/{cam}/intrinsics"][()], dtype=np.float64)
            e = np.asarray(f[f"{CAMERAS}/{cam}/extrinsics"][()], dtype=np.float64)
    except (OSError, KeyError, ValueError) as exc:
        why = " ".join(str(exc).split())[:200]
        raise DataError(f"{path}: corrupt or incomplete depth/camera keys: {why}") from None
    if depth.ndim != 3 or k.shape != (3, 3) or e.shape != (len(depth), 4, 4):
        raise DataError(
            f"{path}: camera '{cam}' depth {depth.shape}, intrinsics {k.shape}, extrinsics {e.shape} "
            "must be (T, H, W), (3, 3), (T, 4, 4)"
        )
    if not (np.isfinite(k).all() and np.isfinite(e).all()):
        raise DataError(f"{path}: camera '{cam}' intrinsics or extrinsics hold NaN or infinite values")
    return depth, k, e
