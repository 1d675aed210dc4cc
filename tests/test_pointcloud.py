"""Point clouds from depth + camera (cogrobot.data.pointcloud): where the points land, cropping, sampling, seeds."""

from __future__ import annotations

import numpy as np
import pytest

from cogrobot.core.errors import DataError
from cogrobot.data.episodes import write_episode
from cogrobot.data.geometry import read_depth, write_episode_with_geometry
from cogrobot.data.pointcloud import PointCloudSpec, back_project, point_cloud, point_clouds
from cogrobot.data.synthetic import synthetic_episode, synthetic_geometry

S, F = 16, 10.0  # image side, focal length in pixels
K = np.array([[F, 0, (S - 1) / 2], [0, F, (S - 1) / 2], [0, 0, 1]])
#: A camera 1 m above the world origin looking straight down: camera x = world x, y = -world y, z = -world z.
DOWN = np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1.0], [0, 0, 0, 1]])
BOX = (slice(4, 8), slice(9, 13))  # rows, columns of a 0.2 m tall box on the floor
EVERYWHERE = (-5, -5, -5, 5, 5, 5)


def scene():
    """(H, W) depth of the floor (z = 0, 1 m away) with a box whose top is at z = 0.2, and an rgb image
    whose red/green channels are the pixel's column/row."""
    depth = np.full((S, S), 1.0, np.float32)
    depth[BOX] = 0.8
    v, u = np.mgrid[0:S, 0:S]
    rgb = np.stack([u * 10, v * 10, np.full_like(u, 7)], -1).astype(np.uint8)
    return depth, rgb


def expected_world(u, v, z_cam):
    """Where pixel (u, v) at camera depth z_cam lies in the world, by hand."""
    x, y = (u - K[0, 2]) / F * z_cam, (v - K[1, 2]) / F * z_cam
    return np.stack([x, -y, 1.0 - z_cam], -1)


def test_points_land_where_the_geometry_says_with_their_pixels_colour():
    depth, rgb = scene()
    spec = PointCloudSpec(num_points=S * S, workspace=EVERYWHERE, color=True)
    cloud = point_cloud(depth, K, DOWN, spec, rgb)
    assert cloud.shape == (S * S, 6) and cloud.dtype == np.float32
    u, v = np.round(cloud[:, 3] * 255 / 10), np.round(cloud[:, 4] * 255 / 10)  # which pixel each point came from
    assert len({(a, b) for a, b in zip(u, v)}) == S * S, "every pixel once when N is the pixel count"
    want = expected_world(u, v, depth[v.astype(int), u.astype(int)])
    np.testing.assert_allclose(cloud[:, :3], want, atol=1e-5)
    top = (v >= 4) & (v < 8) & (u >= 9) & (u < 13)
    np.testing.assert_allclose(cloud[top, 2], 0.2, atol=1e-5)  # the box's top
    np.testing.assert_allclose(cloud[~top, 2], 0.0, atol=1e-5)  # the floor
    np.testing.assert_allclose(cloud[:, 5], 7 / 255, atol=1e-6)


def test_the_workspace_crop_keeps_the_box_and_sampling_gives_n_points():
    depth, _ = scene()
    spec = PointCloudSpec(num_points=8, workspace=(-1, -1, 0.1, 1, 1, 1))  # above the floor: the box alone
    cloud = point_cloud(depth, K, DOWN, spec)
    assert cloud.shape == (8, 3) and len(np.unique(cloud, axis=0)) == 8
    np.testing.assert_allclose(cloud[:, 2], 0.2, atol=1e-5)
    many = point_cloud(depth, K, DOWN, PointCloudSpec(num_points=40, workspace=spec.workspace))
    assert many.shape == (40, 3) and len(np.unique(many, axis=0)) == 16, "16 box pixels, then repeats"
    with pytest.raises(ValueError, match="no depth point inside the workspace box"):
        point_cloud(depth, K, DOWN, PointCloudSpec(workspace=(2, 2, 2, 3, 3, 3)))
    with pytest.raises(ValueError, match="workspace must be"):
        PointCloudSpec(workspace=(0, 0, 0, 1, 1))


def test_farthest_point_sampling_spreads_and_is_deterministic_under_a_seed():
    depth, _ = scene()
    spec = PointCloudSpec(num_points=4, workspace=EVERYWHERE)
    a, b = point_cloud(depth, K, DOWN, spec, seed=3), point_cloud(depth, K, DOWN, spec, seed=3)
    np.testing.assert_array_equal(a, b)
    starts = {tuple(point_cloud(depth, K, DOWN, spec, seed=s)[0]) for s in range(6)}
    assert len(starts) > 1, "the seed picks the first point"
    all_points = point_cloud(depth, K, DOWN, PointCloudSpec(num_points=S * S, workspace=EVERYWHERE))
    far = np.linalg.norm(all_points - a[0], axis=1).max()
    np.testing.assert_allclose(np.linalg.norm(a[1] - a[0]), far, rtol=1e-6)  # the second pick: the farthest point
    # Many steps at once: each step as if alone, its start drawn from (seed, step).
    steps = np.array([5, 9])
    both = point_clouds(np.stack([depth, depth]), K, np.stack([DOWN, DOWN]), spec, seed=3, steps=steps)
    np.testing.assert_array_equal(both[1], point_cloud(depth, K, DOWN, spec, seed=3, step=9))


def textbook_fps(points, n, start):
    """Farthest-point sampling one pick at a time: float32 squared distances summed x + y + z, the first on a tie."""
    nearest, picks = np.full(len(points), np.inf, np.float32), [start]
    for _ in range(n - 1):
        nearest = np.minimum(nearest, ((points - points[picks[-1]]) ** 2).sum(-1))
        picks.append(int(nearest.argmax()))
    return points[picks]


def test_sampling_is_exact_farthest_point_sampling_on_random_depth():
    """Random depths (one frame rounded to float16 as the controller stores it: many exact ties), NaN pixels,
    steps with different point counts sampled in one batch: each cloud is the textbook one, alone or batched."""
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 3.0, (3, S, S)).astype(np.float32)
    depth[1] = depth[1].astype(np.float16)
    depth[2, :6] = 5.0  # far away: step 2 holds fewer points than the others
    depth[rng.random(depth.shape) < 0.1] = np.nan
    ext = np.tile(DOWN, (3, 1, 1)).astype(np.float64)
    ext[:, :2, 3] = rng.uniform(-0.3, 0.3, (3, 2))
    spec = PointCloudSpec(num_points=64, workspace=(-1.5, -1.5, -1.5, 1.5, 1.5, 0.4))
    world = back_project(depth, K, ext)
    batch = point_clouds(depth, K, ext, spec, seed=4, steps=np.array([0, 1, 2]))
    counts = []
    for t in range(3):
        inside = np.all((world[t] >= np.float32(spec.workspace[:3])) & (world[t] <= np.float32(spec.workspace[3:])), -1)
        points, counts = world[t][inside], counts + [int(inside.sum())]
        want = textbook_fps(points, spec.num_points, int(np.random.default_rng((4, t)).integers(len(points))))
        np.testing.assert_array_equal(batch[t], want)
        np.testing.assert_array_equal(point_cloud(depth[t], K, ext[t], spec, seed=4, step=t), want)
    assert counts[2] < min(counts[:2]) and spec.num_points < min(counts), counts


def test_depth_is_read_from_episodes_with_geometry_and_refused_with_a_hint_without(tmp_path):
    path = tmp_path / "ep.hdf5"
    write_episode_with_geometry(path, synthetic_episode(steps=6, size=16, cameras=("top",)), synthetic_geometry())
    depth, k, e = read_depth(path)
    assert depth.shape == (6, 16, 16) and depth.dtype == np.float32 and k.shape == (3, 3) and e.shape == (6, 4, 4)
    clouds = point_clouds(depth, k, e, PointCloudSpec(num_points=32, workspace=EVERYWHERE))
    assert clouds.shape == (6, 32, 3)
    np.testing.assert_allclose(np.sort(np.unique(clouds[..., 2].round(3))), [1.2, 1.5])  # the square, the plane
    with pytest.raises(DataError, match="no depth for camera 'side'.*cameras with depth: top"):
        read_depth(path, "side")
    plain = tmp_path / "plain.hdf5"
    write_episode(plain, synthetic_episode(steps=4, size=16))
    with pytest.raises(DataError, match=r"plain.hdf5: no depth images.*cogrobot sim demos --geometry") as err:
        read_depth(plain)
    assert "\n" not in str(err.value)
