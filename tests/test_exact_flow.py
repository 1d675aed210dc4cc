"""Exact flow from scene geometry on synthetic scenes (analytic motions, masks, resizing) and its stored layout."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from cogrobot.core import DataError
from cogrobot.data.episodes import read_episode, write_episode
from cogrobot.data.exact_flow import clip_exact_flow, clips_exact_flow, exact_flow, geometry_flow, resize_flow
from cogrobot.data.geometry import has_geometry, read_geometry, write_episode_with_geometry
from cogrobot.data.synthetic import synthetic_episode, synthetic_geometry

H = W = 32
F = 30.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])
YS, XS = np.mgrid[0:H, 0:W].astype(np.float64)


def _pose(r=np.eye(3), t=(0, 0, 0)):
    out = np.zeros((3, 4))
    out[:, :3], out[:, 3] = r, t
    return out


def _scene(z=2.0, bodies=2):
    """A fronto-parallel plane at depth z; the right half shows body 1, the left half the world (body 0)."""
    depth = np.full((H, W), z)
    body = np.zeros((H, W), np.int16)
    body[:, W // 2 :] = 1
    pose0 = np.stack([_pose()] * bodies)
    return depth, body, pose0


def test_translation_of_a_body_gives_f_t_over_z():
    depth, body, pose0 = _scene()
    poses = np.stack([np.stack([_pose(), _pose(t=(0.1 * k, 0, 0))]) for k in (1, 2)])  # (2 targets, 2 bodies)
    ex = exact_flow(depth, body, K, np.eye(4), pose0, poses, np.stack([np.eye(4)] * 2))
    for k in (1, 2):
        u = ex.flow[k - 1, ..., 0]
        np.testing.assert_allclose(u[body == 1], F * 0.1 * k / 2.0, atol=1e-5)
        np.testing.assert_allclose(u[body == 0], 0, atol=1e-6)
    np.testing.assert_allclose(ex.flow[..., 1], 0, atol=1e-6)
    assert ex.flow.shape == (2, H, W, 2) and ex.flow.dtype == np.float32 and ex.valid.shape == (2, H, W)


def test_rotation_about_the_optical_axis_rotates_pixels_about_the_principal_point():
    depth, body, pose0 = _scene()
    body[:] = 1
    theta = np.deg2rad(10)
    r = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]])
    c = np.array([0, 0, 2.0])  # the point of the plane on the optical axis
    poses = np.stack([_pose(), _pose(r, c - r @ c)])[None]
    ex = exact_flow(depth, body, K, np.eye(4), pose0, poses, np.eye(4)[None])
    px, py = XS - K[0, 2], YS - K[1, 2]
    want_x = np.cos(theta) * px - np.sin(theta) * py + K[0, 2]
    want_y = np.sin(theta) * px + np.cos(theta) * py + K[1, 2]
    np.testing.assert_allclose(ex.flow[0, ..., 0], want_x - XS, atol=1e-4)
    np.testing.assert_allclose(ex.flow[0, ..., 1], want_y - YS, atol=1e-4)


def test_camera_motion_over_a_static_world_and_a_rotated_camera():
    depth, body, pose0 = _scene()
    body[:] = 0
    cam = np.eye(4)
    cam[0, 3] = 0.2  # the camera moves right: the world moves left in the image
    ex = exact_flow(depth, body, K, np.eye(4), pose0, pose0[None], cam[None])
    np.testing.assert_allclose(ex.flow[0, ..., 0], -F * 0.2 / 2.0, atol=1e-5)
    # a camera whose axes are not the world's: same relative motion, same flow
    rot = np.eye(4)
    rot[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # camera z = world x (a MuJoCo-like pose)
    moved = rot.copy()
    moved[:3, 3] = rot[:3, :3] @ [0.2, 0, 0]
    ex2 = exact_flow(depth, body, K, rot, pose0, pose0[None], moved[None])
    np.testing.assert_allclose(ex2.flow, ex.flow, atol=1e-5)


def test_out_of_view_pixels_are_marked():
    depth, body, pose0 = _scene()
    poses = np.stack([_pose(), _pose(t=(0.49, 0, 0))])[None]  # body 1 moves 7.35 px right
    ex = exact_flow(depth, body, K, np.eye(4), pose0, poses, np.eye(4)[None])
    gone = (body == 1) & (XS + 7.35 >= W - 0.5)
    np.testing.assert_array_equal(ex.out_of_view[0], gone)
    np.testing.assert_array_equal(ex.valid[0], ~gone)
    behind = exact_flow(
        depth, body, K, np.eye(4), pose0, np.stack([_pose(), _pose(t=(0, 0, -3))])[None], np.eye(4)[None]
    )
    assert behind.out_of_view[0][body == 1].all()  # behind the camera


def test_occluded_pixels_are_marked_and_a_static_tilted_scene_has_none():
    # a tilted plane z = 2 + 0.03 x (steep at this focal length), float16 as stored: nothing moves, nothing hidden
    depth = (2.0 + 0.03 * (XS - W / 2)).astype(np.float16)
    body = np.ones((H, W), np.int16)
    pose0 = np.stack([_pose()] * 3)
    ex = exact_flow(depth, body, K, np.eye(4), pose0, pose0[None], np.eye(4)[None], depths=depth[None])
    assert not ex.occluded.any() and ex.valid.all()
    assert np.abs(ex.flow).max() < 1e-3
    # body 2, a card at z = 1 over the centre at step 1, hides the plane behind it
    card = np.zeros((H, W), bool)
    card[8:24, 8:24] = True
    depth1 = np.where(card, 1.0, depth.astype(np.float64)).astype(np.float16)
    ex = exact_flow(depth, body, K, np.eye(4), pose0, pose0[None], np.eye(4)[None], depths=depth1[None])
    # static pixels project onto their own pixel centre and are compared with that pixel alone,
    # so the card's border pixels are hidden too, and the plane's pixels next to it are not
    np.testing.assert_array_equal(ex.occluded[0], card)
    np.testing.assert_array_equal(ex.valid[0], ~card)
    # a point between pixel centres is compared with its four neighbours: across the card's edge it stays visible
    shift = np.stack([_pose(), _pose(t=(0.5 * 2.0 / F, 0, 0))])  # half a pixel right
    ex = exact_flow(depth, body, K, np.eye(4), pose0[:2], shift[None], np.eye(4)[None], depths=depth1[None])
    assert ex.occluded[0][8:24, 9:23].all() and not ex.occluded[0][8:24, 23].any()


def test_background_moves_with_the_world_and_bodiless_pixels_are_unknown():
    depth, body, pose0 = _scene()
    body[0, 0], body[0, 1] = -1, -2
    poses = np.stack([_pose(), _pose(t=(0.1, 0, 0))])[None]
    ex = exact_flow(depth, body, K, np.eye(4), pose0, poses, np.eye(4)[None])
    assert ex.valid[0, 0, 0] and np.abs(ex.flow[0, 0, 0]).max() < 1e-6
    assert not ex.valid[0, 0, 1] and ex.unknown[0, 1] and ex.unknown.sum() == 1


def test_resize_flow_scales_and_averages_only_valid_pixels():
    flow = np.full((2, 64, 64, 2), 2.0, np.float32)
    valid = np.ones((2, 64, 64), bool)
    flow[0, :2, :2] = 100.0  # garbage under the mask must not leak into the average
    valid[0, :2, :2] = False
    out, mask = resize_flow(flow, valid, 32)
    assert out.shape == (2, 32, 32, 2) and mask.shape == (2, 32, 32)
    np.testing.assert_allclose(out[mask], 1.0, atol=1e-5)
    assert not mask[0, 0, 0] and mask[0, 0, 1] and mask[1].all()
    # a partly valid output pixel: valid from half its area on (min_valid)
    valid[1, 10, 10] = valid[1, 10, 11] = False
    _, mask = resize_flow(flow, valid, 32, min_valid=0.5)
    assert mask[1, 5, 5]
    _, strict = resize_flow(flow, valid, 32, min_valid=1.0)
    assert not strict[1, 5, 5]
    # a wide image is centre-cropped to a square first, as resize_frames crops the frames
    wide = np.zeros((1, 32, 48, 2), np.float32)
    wide[0, :, 8:40, 0] = 3.0
    out, _ = resize_flow(wide, np.ones((1, 32, 48), bool), 16)
    np.testing.assert_allclose(out[..., 0], 1.5, atol=1e-5)


def test_geometry_round_trip_beside_an_unchanged_episode(tmp_path):
    ep = synthetic_episode(steps=6, size=16, cameras=("top",))
    geo = synthetic_geometry()
    path = tmp_path / "ep.hdf5"
    write_episode_with_geometry(path, ep, geo)
    back = read_episode(path)  # the episode reader neither needs nor sees the geometry
    np.testing.assert_array_equal(back.images["top"], ep.images["top"])
    assert back.cameras == ["top"] and has_geometry(path) and has_geometry(path, "top")
    g = read_geometry(path, "top", steps=[4, 0, 4])
    assert g.depth["top"].dtype == np.float16 and g.depth["top"].shape == (3, 16, 16)
    np.testing.assert_array_equal(g.body["top"], geo.body["top"][[4, 0, 4]])
    np.testing.assert_allclose(g.depth["top"], geo.depth["top"][[4, 0, 4]], rtol=1e-3)
    np.testing.assert_allclose(g.body_pose, geo.body_pose[[4, 0, 4]], atol=1e-7)
    assert g.body_names == ("world", "cube") and list(g.steps) == [4, 0, 4]
    with h5py.File(path) as f:
        assert f["observations/depth/top"].compression == "gzip" and f["geometry"].attrs["version"] == 1
    with pytest.raises(DataError, match="no geometry for camera 'side'; cameras with geometry: top"):
        read_geometry(path, "side")
    with pytest.raises(DataError, match="outside the episode's 6 steps"):
        read_geometry(path, steps=[6])


def test_episode_without_geometry_still_loads_and_says_how_to_record_it(tmp_path):
    path = tmp_path / "plain.hdf5"
    write_episode(path, synthetic_episode(steps=4, size=8))
    assert not has_geometry(path) and len(read_episode(path)) == 4
    with pytest.raises(DataError, match="--geometry"):
        read_geometry(path)


def test_mismatched_geometry_is_refused_before_writing(tmp_path):
    geo = synthetic_geometry(steps=5)
    with pytest.raises(DataError, match="geometry has 5 steps but the episode has 6"):
        write_episode_with_geometry(tmp_path / "x.hdf5", synthetic_episode(steps=6, size=16, cameras=("top",)), geo)
    assert not list(tmp_path.iterdir())


def test_clip_exact_flow_reads_the_clip_and_resizes_like_the_frames(tmp_path):
    ep = synthetic_episode(steps=6, size=16, cameras=("top",))
    geo = synthetic_geometry()
    path = tmp_path / "ep.hdf5"
    write_episode_with_geometry(path, ep, geo)
    idx = np.array([0, 2, 4])
    flow, valid = clip_exact_flow(path, "top", idx, 8)
    assert flow.shape == (2, 8, 8, 2) and valid.shape == (2, 8, 8)
    direct = geometry_flow(read_geometry(path, "top", idx))
    want, want_valid = resize_flow(direct.flow, direct.valid, 8)
    np.testing.assert_allclose(flow, want, atol=1e-6)
    np.testing.assert_array_equal(valid, want_valid)
    # the cube's pixels move f * dx / z = 15 * 0.04 / 1.2 = 0.5 render px per 2 steps: 0.25 px at half size
    cube = geo.body["top"][0, 4:10, 4:9]
    assert cube.all() and np.allclose(direct.flow[0][4:10, 4:9, 0], 0.5, atol=2e-3)
    assert np.allclose(direct.flow[1][4:10, 4:9, 0], 1.0, atol=4e-3)
    several = list(clips_exact_flow(path, "top", [idx, idx + 1], 16))
    assert len(several) == 2 and np.allclose(several[0][0], direct.flow, atol=1e-6)


def test_lerobot_export_and_aloha_import_of_an_episode_with_geometry(tmp_path):
    from cogrobot.data.importers import import_episodes
    from cogrobot.data.lerobot import export_lerobot, iter_lerobot

    ep = synthetic_episode(steps=6, size=16, cameras=("top",))
    write_episode_with_geometry(tmp_path / "eps" / "ep.hdf5", ep, synthetic_geometry())
    export_lerobot(tmp_path / "eps", tmp_path / "lr")
    (_, back), *_ = list(iter_lerobot(tmp_path / "lr"))
    np.testing.assert_array_equal(back.images["top"], ep.images["top"])
    import_episodes(tmp_path / "eps", "aloha-hdf5", tmp_path / "imported", progress=False)
    np.testing.assert_array_equal(read_episode(tmp_path / "imported/ep.hdf5").images["top"], ep.images["top"])
