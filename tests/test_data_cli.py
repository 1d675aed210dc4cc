"""The data CLI end to end on files written by raw h5py (not our writer): import, inspect, prepare, stats, preview."""

import json

import cv2
import h5py
import imageio.v3 as iio
import numpy as np
import pytest
from click.testing import CliRunner

from cogrobot.cli import main
from cogrobot.data.episodes import read_episode, write_episode
from cogrobot.data.lerobot import export_lerobot, iter_lerobot
from cogrobot.data.synthetic import moving_square_frames, synthetic_episode
from cogrobot.registry import get_registry

T = 40


def _jpeg(frames):
    return [
        np.frombuffer(cv2.imencode(".jpg", cv2.cvtColor(f, cv2.COLOR_RGB2BGR))[1].tobytes(), np.uint8) for f in frames
    ]


def _write_act(path, velocity, jpeg=False):
    """An ACT/RDT-layout file as other programs write it: two cameras, optional JPEG frames, float64 arrays."""
    with h5py.File(path, "w") as f:
        f.attrs["sim"] = True
        img = f.create_group("observations/images")
        for i, cam in enumerate(("top", "left_wrist")):
            frames = moving_square_frames(T, 40, velocity, seed=i)
            if jpeg:
                d = img.create_dataset(cam, (T,), dtype=h5py.vlen_dtype(np.uint8))
                for t, buf in enumerate(_jpeg(frames)):
                    d[t] = buf
            else:
                img.create_dataset(cam, data=frames)
        f.create_dataset("observations/qpos", data=np.zeros((T, 14)))
        f.create_dataset("action", data=np.linspace(0, 1, T * 14).reshape(T, 14))


def _run(*args):
    res = CliRunner().invoke(main, [str(a) for a in args])
    return res.exit_code, res.output


def test_act_files_import_prepare_stats_preview(tmp_path):
    src = tmp_path / "act"
    src.mkdir()
    for i in range(3):
        _write_act(src / f"episode_{i}.hdf5", (1.0 + 0.2 * i, 0.5), jpeg=(i == 2))
    code, out = _run(
        "data",
        "import",
        src,
        "--format",
        "aloha-hdf5",
        "--out",
        tmp_path / "eps",
        "--camera",
        "top",
        "--instruction",
        "push the block",
    )
    assert code == 0, out
    assert "imported 3 episodes" in out
    ep = read_episode(tmp_path / "eps/episode_2.hdf5")
    assert ep.cameras == ["top"] and ep.instruction == "push the block" and len(ep) == T
    raw = moving_square_frames(T, 40, (1.4, 0.5), seed=0)
    assert np.abs(ep.images["top"].astype(int) - raw).mean() < 6  # JPEG-decoded frames, RGB order kept

    code, out = _run("data", "inspect", tmp_path / "eps")
    assert code == 0 and "3 episode files" in out and "push the block" in out
    code, out = _run("data", "inspect", tmp_path / "eps/episode_0.hdf5")
    assert code == 0 and "camera top: (40, 40, 40, 3) uint8" in out

    prep = tmp_path / "prep"
    code, out = _run(
        "data",
        "prepare",
        tmp_path / "eps",
        "--out",
        prep,
        "--size",
        "32",
        "--workers",
        "1",
        "--set",
        "data.val_fraction=0.34",
        "--flow",
        "farneback",
    )
    assert code == 0, out
    assert "prepared" in out and "'train': 4" in out  # 2 train episodes x starts 0, 4
    code, out = _run(
        "data",
        "prepare",
        tmp_path / "eps",
        "--out",
        prep,
        "--size",
        "32",
        "--workers",
        "1",
        "--set",
        "data.val_fraction=0.34",
        "--flow",
        "farneback",
    )
    assert code == 0 and out.startswith("reused")
    code, out = _run("data", "stats", prep)
    assert code == 0, out
    lines = out.splitlines()
    assert lines[0].split() == ["SPLIT", "EPISODES", "SAMPLES", "STRIDE", "INTERVAL", "FILTERED"]
    assert lines[1].split() == ["train", "2", "4", "4", "2", "0"] and lines[2].split()[:4] == ["val", "1", "1", "16"]
    code, out = _run("data", "inspect", prep)
    assert code == 0 and "flow farneback" in out
    code, out = _run(
        "data",
        "prepare",
        tmp_path / "eps",
        "--out",
        tmp_path / "rt",
        "--size",
        "16",
        "--workers",
        "1",
        "--preset",
        "robotwin",
        "--set",
        "data.val_fraction=0",
    )
    # robotwin (stride 1, interval 4) although the run config pins 4/2: 65-step clips, longer than these episodes
    assert code == 2 and "no usable episode" in out and "shorter than one clip (65 steps)" in out
    code, out = _run("data", "preview", prep, "--out", tmp_path / "pv/preview.png", "--clips", "2")
    assert code == 0, out
    grid = iio.imread(tmp_path / "pv/preview.png")
    anim = iio.imread(tmp_path / "pv/preview.gif", index=None)
    assert grid.shape[0] == 2 * (4 * 34 + 2) and anim.shape[0] == 17
    code, out = _run("data", "preview", prep, "--out", tmp_path / "pv/clip.mp4", "--clips", "1", "--split", "val")
    assert code == 0 and "clip.png and" in out
    assert iio.imread(tmp_path / "pv/clip.mp4", index=None).shape[0] == 17
    for bad in ("0", "-3"):  # a usage error naming the option, not a traceback
        code, out = _run("data", "preview", prep, "--out", tmp_path / "pv/x.png", "--clips", bad)
        assert code == 2 and "'--clips'" in out and "Traceback" not in out


def test_robomind_import(tmp_path):
    path = tmp_path / "trajectory.hdf5"
    frames = moving_square_frames(12, 32, (1, 0))
    with h5py.File(path, "w") as f:
        d = f.create_dataset("observations/rgb_images/camera_front", (12,), dtype=h5py.vlen_dtype(np.uint8))
        for t, buf in enumerate(_jpeg(frames)):
            d[t] = buf
        f.create_dataset("puppet/joint_position", data=np.arange(12 * 14, dtype=np.float64).reshape(12, 14))
        f.create_dataset("master/joint_position", data=np.ones((12, 14)))
        f.create_dataset("language_raw", data=np.array([b"fold the towel"]))
    code, out = _run("data", "import", path, "--format", "robomind-hdf5", "--out", tmp_path / "eps")
    assert code == 0, out
    ep = read_episode(tmp_path / "eps/trajectory.hdf5")
    assert ep.instruction == "fold the towel" and ep.embodiment == "agilex" and (ep.action == 1).all()
    assert ep.cameras == ["camera_front"] and ep.qpos[3, 0] == 42
    code, out = _run("data", "import", path, "--format", "robomind-hdf5", "--out", tmp_path / "e2", "--camera", "x")
    assert code == 2 and "unknown camera 'x'; valid cameras: camera_front" in out
    assert "imported 0 episodes" not in out


def test_lerobot_export_reads_back_identically(tmp_path):
    eps = [
        synthetic_episode(steps=9 + i, size=16, seed=i, cameras=("top", "wrist"), instruction=f"task {i % 2}")
        for i in range(3)
    ]
    for i, e in enumerate(eps):
        write_episode(tmp_path / "eps" / f"ep{i}.hdf5", e)
    code, out = _run("data", "export", tmp_path / "eps", "--out", tmp_path / "lr")
    assert code == 0, out
    back = dict(iter_lerobot(tmp_path / "lr"))
    assert list(back) == ["episode_000000", "episode_000001", "episode_000002"]
    for e, b in zip(eps, back.values()):
        for cam in e.cameras:
            np.testing.assert_array_equal(b.images[cam], e.images[cam])
        np.testing.assert_array_equal(b.qpos, e.qpos)
        np.testing.assert_array_equal(b.action, e.action)
        assert (b.instruction, b.fps, b.embodiment) == (e.instruction, e.fps, e.embodiment)
    code, out = _run(
        "data", "import", tmp_path / "lr", "--format", "lerobot", "--out", tmp_path / "again", "--camera", "wrist"
    )
    assert code == 0 and "imported 3 episodes" in out
    np.testing.assert_array_equal(
        read_episode(tmp_path / "again/episode_000001.hdf5").images["wrist"], eps[1].images["wrist"]
    )
    code, out = _run("data", "inspect", tmp_path / "lr")
    assert code == 0 and "LeRobot v3.0" in out and "observation.images.top video[16, 16, 3]" in out
    features = json.loads((tmp_path / "lr/meta/info.json").read_text())["features"]
    joints = get_registry().build("embodiment", eps[0].embodiment).joint_names  # issue 16 item 16: not null
    assert features["action"]["names"] == joints and features["observation.state"]["names"] == joints
    with pytest.raises(Exception, match="already holds a LeRobot dataset"):
        export_lerobot(tmp_path / "eps", tmp_path / "lr")


def test_errors_are_one_line(tmp_path):
    (tmp_path / "junk.hdf5").write_bytes(b"\x00" * 100)
    code, out = _run("data", "inspect", tmp_path / "junk.hdf5")
    assert code == 2 and out.count("\n") == 1 and "junk.hdf5: not a readable HDF5 file" in out
    code, out = _run("data", "stats", tmp_path)
    assert code == 2 and "not a prepared dataset" in out
    code, out = _run("data", "import", tmp_path, "--format", "aloha-hdf5", "--out", tmp_path / "o", "--strict")
    assert code == 2 and "junk.hdf5" in out
