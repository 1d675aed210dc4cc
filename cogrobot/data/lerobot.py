"""LeRobotDataset v3.0 folders: read them as Episodes, and export our episodes to one.

Layout (v3.0 packs many episodes per file)::

    meta/info.json                                   schema, fps, path templates
    meta/tasks.parquet                               task string (pandas index "task") -> task_index
    meta/episodes/chunk-000/file-000.parquet         per episode: length, tasks, data/video file + offsets
    meta/stats.json                                  min/max/mean/std/count per feature
    data/chunk-000/file-000.parquet                  one row per frame: observation.state, action, indices
    videos/observation.images.<cam>/chunk-000/file-000.mp4   all episodes of a camera, back to back

The exporter writes H.264 with ``libx264rgb -qp 0`` by default: lossless RGB, so an export reads back
identically (``lossless=False`` writes ordinary yuv420p H.264: smaller, lossy). Only pyarrow and the
ffmpeg that imageio-ffmpeg ships are needed; nothing is downloaded.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cogrobot.core.errors import DataError, choices
from cogrobot.core.types import Episode
from cogrobot.data.episodes import list_episodes, read_episode
from cogrobot.io import write_json

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
IMAGE_PREFIX = "observation.images."


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise DataError("LeRobot datasets need pyarrow: pip install 'cogrobot[lerobot]'") from None
    return pa, pq


# ---------------------------------------------------------------------------------------------- read
def _read_video(path: Path) -> np.ndarray:
    """(N, H, W, 3) uint8 RGB frames of an mp4."""
    import imageio_ffmpeg

    if not path.is_file():
        raise DataError(f"{path}: video file not found")
    try:
        gen = imageio_ffmpeg.read_frames(str(path), pix_fmt="rgb24")
        meta = next(gen)
        w, h = meta["size"]
        frames = [np.frombuffer(b, np.uint8).reshape(h, w, 3) for b in gen]
    except (RuntimeError, OSError, StopIteration) as exc:
        raise DataError(f"{path}: cannot decode video: {' '.join(str(exc).split())[:160]}") from None
    return np.stack(frames) if frames else np.zeros((0, h, w, 3), np.uint8)


def _tasks(root: Path) -> dict[int, str]:
    _, pq = _pa()
    path = root / "meta/tasks.parquet"
    if not path.is_file():
        return {}
    t = pq.read_table(path).to_pydict()
    names = t.get("task") or t.get("__index_level_0__") or []
    return {int(i): str(n) for i, n in zip(t["task_index"], names)}


def iter_lerobot(
    root, camera: str | None = None, instruction: str | None = None, embodiment: str | None = None
) -> Iterator[tuple[str, Episode | DataError]]:
    """Yield (name, Episode) for each episode of a local LeRobot v3 folder; a bad episode yields a DataError."""
    _, pq = _pa()
    root = Path(root)
    info_path = root / "meta/info.json"
    if not info_path.is_file():
        raise DataError(f"{root}: not a LeRobot dataset (no meta/info.json)")
    info = json.loads(info_path.read_text())
    version = str(info.get("codebase_version", "?"))
    if not version.startswith("v3"):
        raise DataError(f"{info_path}: LeRobot {version} is not supported; convert it to v3.0 with lerobot's converter")
    feats = info.get("features", {})
    videos = sorted(k for k, v in feats.items() if v.get("dtype") == "video")
    short = {k[len(IMAGE_PREFIX) :] if k.startswith(IMAGE_PREFIX) else k: k for k in videos}
    if camera is not None:
        key = short.get(camera, camera if camera in videos else None)
        if key is None:
            raise DataError(f"{root}: unknown camera '{camera}'; valid cameras: {choices(short)}")
        short = {n: k for n, k in short.items() if k == key}
    if not short:
        raise DataError(f"{info_path}: no video features; only video cameras are supported")
    for key in ("observation.state", "action"):
        if key not in feats:
            raise DataError(f"{info_path}: missing feature '{key}'")
    ep_files = sorted((root / "meta/episodes").rglob("*.parquet"))
    if not ep_files:
        raise DataError(f"{root}: no episode metadata under meta/episodes/")
    rows = []
    for p in ep_files:
        t = pq.read_table(p).to_pylist()
        rows.extend(t)
    rows.sort(key=lambda r: int(r["episode_index"]))
    tasks = _tasks(root)
    fps = float(info.get("fps", 30))
    data_tpl, video_tpl = info.get("data_path", DATA_PATH), info.get("video_path", VIDEO_PATH)
    data_cache: dict[Path, dict] = {}
    video_cache: dict[Path, np.ndarray] = {}
    for r in rows:
        e = int(r["episode_index"])
        name = f"episode_{e:06d}"
        try:
            dpath = root / data_tpl.format(chunk_index=int(r["data/chunk_index"]), file_index=int(r["data/file_index"]))
            if dpath not in data_cache:
                if not dpath.is_file():
                    raise DataError(f"{dpath}: data file not found")
                data_cache[dpath] = pq.read_table(dpath).to_pydict()
            d = data_cache[dpath]
            sel = np.flatnonzero(np.asarray(d["episode_index"]) == e)
            sel = sel[np.argsort(np.asarray(d["frame_index"])[sel])]
            qpos = np.asarray([d["observation.state"][i] for i in sel], np.float32)
            action = np.asarray([d["action"][i] for i in sel], np.float32)
            images = {}
            for cam, key in short.items():
                vpath = root / video_tpl.format(
                    video_key=key,
                    chunk_index=int(r[f"videos/{key}/chunk_index"]),
                    file_index=int(r[f"videos/{key}/file_index"]),
                )
                if vpath not in video_cache:
                    video_cache = {vpath: _read_video(vpath)}  # keep one decoded file in memory
                start = int(round(float(r[f"videos/{key}/from_timestamp"]) * fps))
                frames = video_cache[vpath][start : start + len(sel)]
                if len(frames) != len(sel):
                    raise DataError(
                        f"{vpath}: episode {e} needs frames {start}..{start + len(sel)}, "
                        f"the video has {len(video_cache[vpath])}"
                    )
                images[cam] = frames
            ep_tasks = list(r.get("tasks") or [])
            tid = d.get("task_index", [None])[sel[0]] if len(sel) and "task_index" in d else None
            text = ep_tasks[0] if ep_tasks else (tasks.get(int(tid)) if tid is not None else None)
            ep = Episode(
                images=images,
                qpos=qpos,
                action=action,
                instruction=text or instruction or "",
                embodiment=embodiment or str(info.get("robot_type") or ""),
                fps=fps,
                attrs={"source": str(root), "source_format": "lerobot", "episode_index": e},
            )
            ep.validate(f"{root} episode {e}")
        except DataError as exc:
            yield name, exc
            continue
        yield name, ep


# -------------------------------------------------------------------------------------------- export
def _write_video(path: Path, frames: np.ndarray, fps: float, lossless: bool) -> None:
    import imageio_ffmpeg

    path.parent.mkdir(parents=True, exist_ok=True)
    _, h, w, _ = frames.shape
    if lossless:
        kw = {"codec": "libx264rgb", "pix_fmt_out": "rgb24", "output_params": ["-qp", "0", "-preset", "veryfast"]}
    else:
        kw = {"codec": "libx264", "pix_fmt_out": "yuv420p", "output_params": ["-crf", "18", "-preset", "veryfast"]}
    tmp = path.with_name(f".{path.name}.tmp.mp4")
    writer = imageio_ffmpeg.write_frames(
        str(tmp), (w, h), fps=fps, pix_fmt_in="rgb24", macro_block_size=1, ffmpeg_log_level="error", **kw
    )
    writer.send(None)
    for f in frames:
        writer.send(np.ascontiguousarray(f))
    writer.close()
    tmp.replace(path)


def _stats(x: np.ndarray, axis) -> dict:
    return {
        "min": x.min(axis).tolist(),
        "max": x.max(axis).tolist(),
        "mean": x.mean(axis).tolist(),
        "std": x.std(axis).tolist(),
        "count": [int(np.prod([x.shape[a] for a in np.atleast_1d(axis)]))],
    }


def export_lerobot(
    episodes,
    out,
    camera: str | None = None,
    lossless: bool = True,
    robot_type: str | None = None,
    joint_names=None,
) -> dict:
    """Write our episode files (a folder or a list of paths) as one LeRobot v3.0 dataset folder ``out``.

    ``joint_names``: embodiment name -> its joint names (or None when unknown), e.g. from the registry's
    embodiments; they become the ``names`` of ``action`` and ``observation.state`` when they match the
    vectors' length (LeRobot's tools label plots and policies by them), else those stay null.
    """
    pa, pq = _pa()
    paths = episodes if isinstance(episodes, (list, tuple)) else list_episodes(episodes)
    eps = [read_episode(p, camera=camera) for p in paths]
    if not eps:
        raise DataError(f"{episodes}: no episode files to export")
    out = Path(out)
    if (out / "meta/info.json").exists():
        raise DataError(f"{out}: already holds a LeRobot dataset; choose an empty folder")
    first = eps[0]
    cams = first.cameras
    for p, ep in zip(paths, eps):
        if (
            ep.cameras != cams
            or ep.qpos.shape[1] != first.qpos.shape[1]
            or ep.fps != first.fps
            or any(ep.images[c].shape[1:] != first.images[c].shape[1:] for c in cams)
        ):
            raise DataError(f"{p}: cameras, image sizes, fps or joint dims differ from {paths[0]}; export them apart")
    fps = float(first.fps)
    task_list = sorted({ep.instruction for ep in eps})
    task_id = {t: i for i, t in enumerate(task_list)}
    lengths = [len(ep) for ep in eps]
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    state = np.concatenate([ep.qpos for ep in eps]).astype(np.float32)
    action = np.concatenate([ep.action for ep in eps]).astype(np.float32)
    frame_index = np.concatenate([np.arange(n) for n in lengths])
    episode_index = np.concatenate([np.full(n, i) for i, n in enumerate(lengths)])
    d = state.shape[1]
    data = pa.table(
        {
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.ravel()), d),
            "action": pa.FixedSizeListArray.from_arrays(pa.array(action.ravel()), action.shape[1]),
            "timestamp": pa.array((frame_index / fps).astype(np.float32)),
            "frame_index": pa.array(frame_index.astype(np.int64)),
            "episode_index": pa.array(episode_index.astype(np.int64)),
            "index": pa.array(np.arange(len(state), dtype=np.int64)),
            "task_index": pa.array(
                np.concatenate([np.full(n, task_id[ep.instruction]) for n, ep in zip(lengths, eps)]).astype(np.int64)
            ),
        }
    )
    (out / "data/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(data, out / DATA_PATH.format(chunk_index=0, file_index=0))
    features, stats = {}, {"observation.state": _stats(state, 0), "action": _stats(action, 0)}
    for cam in cams:
        key = IMAGE_PREFIX + cam
        frames = np.concatenate([ep.images[cam] for ep in eps])
        _write_video(out / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0), frames, fps, lossless)
        h, w = frames.shape[1:3]
        features[key] = {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": h,
                "video.width": w,
                "video.codec": "h264",
                "video.pix_fmt": "rgb24" if lossless else "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }
        s = _stats(frames[:: max(1, len(frames) // 64)].astype(np.float32) / 255.0, (0, 1, 2))
        stats[key] = {k: [[[v]] for v in vals] if k != "count" else vals for k, vals in s.items()}
    names = joint_names(first.embodiment) if joint_names is not None and first.embodiment else None
    for key, arr in (("observation.state", state), ("action", action)):
        fit = names is not None and len(names) == arr.shape[1]
        features[key] = {"dtype": "float32", "shape": [arr.shape[1]], "names": list(names) if fit else None}
    for key, dtype in (
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ):
        features[key] = {"dtype": dtype, "shape": [1], "names": None}
    ep_cols = {
        "episode_index": list(range(len(eps))),
        "tasks": [[ep.instruction] for ep in eps],
        "length": lengths,
        "data/chunk_index": [0] * len(eps),
        "data/file_index": [0] * len(eps),
        "dataset_from_index": offsets[:-1].tolist(),
        "dataset_to_index": offsets[1:].tolist(),
        "meta/episodes/chunk_index": [0] * len(eps),
        "meta/episodes/file_index": [0] * len(eps),
    }
    for cam in cams:
        key = IMAGE_PREFIX + cam
        ep_cols[f"videos/{key}/chunk_index"] = [0] * len(eps)
        ep_cols[f"videos/{key}/file_index"] = [0] * len(eps)
        ep_cols[f"videos/{key}/from_timestamp"] = (offsets[:-1] / fps).tolist()
        ep_cols[f"videos/{key}/to_timestamp"] = (offsets[1:] / fps).tolist()
    for key, arr in (("observation.state", state), ("action", action)):
        for name, fn in (("min", np.min), ("max", np.max), ("mean", np.mean), ("std", np.std)):
            ep_cols[f"stats/{key}/{name}"] = [fn(arr[a:b], 0).tolist() for a, b in zip(offsets[:-1], offsets[1:])]
        ep_cols[f"stats/{key}/count"] = [[n] for n in lengths]
    (out / "meta/episodes/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(ep_cols), out / EPISODES_PATH)
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
    }
    tasks = pa.table({"task_index": pa.array(range(len(task_list)), pa.int64()), "task": pa.array(task_list)})
    pq.write_table(tasks.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), out / "meta/tasks.parquet")
    write_json(out / "meta/stats.json", stats)
    info = {
        "codebase_version": "v3.0",
        "robot_type": robot_type or first.embodiment or None,
        "total_episodes": len(eps),
        "total_frames": int(offsets[-1]),
        "total_tasks": len(task_list),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "fps": fps,
        "splits": {"train": f"0:{len(eps)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": features,
    }
    write_json(out / "meta/info.json", info)  # last: a folder with info.json is complete
    return {
        "out": str(out),
        "episodes": len(eps),
        "frames": int(offsets[-1]),
        "cameras": cams,
        "tasks": len(task_list),
        "lossless": lossless,
    }
