"""Benchmark point-cloud preparation (dp3's observations): this tree against the torch sampler it replaced.

``cogrobot.data.pointcloud`` makes every cloud dp3 sees: back-projection, the workspace crop and
farthest-point sampling (FPS), whose N-step loop is nearly all of the time. Until this benchmark's commit
the loop ran as torch operations (``reference_fps`` below, kept here only as the reference); it now runs
as numpy operations in place on preallocated arrays. Both are exact FPS (each pick the point farthest from
the earlier picks, the first on a tie) in float32, but torch's ``addcmul_`` fuses the multiply-add of the
squared distance (one rounding) where numpy rounds the product and the sum apart: the distances can differ
in the last bit, so where two candidates lie within a rounding of each other (exact ties, as a flat scene's
float16 depth gives) the two may pick different ones. The benchmark counts the clouds they make alike and
checks every cloud of this tree, and the reference's where they differ, to be exact FPS (each pick's
distance to the earlier picks is the largest of any point's, to a relative 1e-5). It then times them,
alternating the two in each round (reference first in odd rounds, this tree first in even ones) so that
both see the same machine load:

- observation: ``point_cloud`` of one step, the call dp3's controller makes every control step (float16
  depth, as the controller rounds it), round-robin over a stream of steps
- dataset:     ``point_clouds`` of the whole stream at once, the call the policy dataset makes per episode,
               per step

on ``synthetic_geometry``'s scene (a plane 1.5 m away, a square 1.2 m away moving across it) at the
simulators' default image size (``MujocoArmsConfig.image_size``, 64; --quick 16) with the workspace box
holding every pixel (``bench_policy.EVERY_PIXEL``: 64 x 64 = 4096 points to sample from, the costliest
case) and dp3's default 512 points (--quick 32). The check also covers random depth frames (random depths,
background and NaN pixels, a box that crops a random part, so steps of one batch hold different counts).
Figures are process-CPU medians (wall beside them); ``ref/new`` is the median of the per-round ratios,
min-max beside it; on a shared machine the ratios are the meaningful part.

    OMP_NUM_THREADS=1 nice -n 19 .venv/bin/python benchmarks/bench_pointcloud.py           # 5 rounds
    .venv/bin/python benchmarks/bench_pointcloud.py --quick                                # checks that it runs
"""

from __future__ import annotations

import argparse
import os
import statistics
from contextlib import contextmanager

import numpy as np
import torch
from bench_policy import EVERY_PIXEL, timed  # the box bench_policy's dp3 rows use (every pixel a point); its timer

from cogrobot.data import pointcloud
from cogrobot.data.pointcloud import PointCloudSpec, point_cloud, point_clouds


def reference_fps(points, count, n: int, starts):
    """The farthest-point sampling of cogrobot.data.pointcloud before this benchmark's commit (a torch loop),
    behind the numpy signature of today's: (B, M, 3) float32, (B,) counts, n, (B,) starts -> (B, n)."""
    points, count, starts = (torch.from_numpy(np.ascontiguousarray(a)) for a in (points, count, starts))
    b, m, _ = points.shape
    rows, xyz = torch.arange(b), points.permute(2, 0, 1).contiguous()  # (3, B, M)
    dist = torch.full((b, m), float("inf"))
    dist[torch.arange(m)[None, :] >= count[:, None]] = -1.0  # padding: below any real distance
    picked = torch.empty((b, n), dtype=torch.long)
    current, d, tmp = starts.clone(), torch.empty(b, m), torch.empty(b, m)
    for i in range(n):
        picked[:, i] = current
        c = points[rows, current]  # (B, 3): the newest pick of each row
        torch.sub(xyz[0], c[:, 0:1], out=d).square_()
        for axis in (1, 2):
            torch.sub(xyz[axis], c[:, axis : axis + 1], out=tmp)
            d.addcmul_(tmp, tmp)  # d: squared distance to the newest pick
        torch.minimum(dist, d, out=dist)
        current = dist.argmax(1)
    return picked.numpy()


@contextmanager
def sampler(fps):
    """Make cogrobot.data.pointcloud sample with ``fps`` (None: this tree's own)."""
    own = pointcloud.farthest_point_sample
    pointcloud.farthest_point_sample = fps or own
    try:
        yield
    finally:
        pointcloud.farthest_point_sample = own


def random_frames(steps: int, size: int, seed: int = 1):
    """(steps, S, S) random depths 0.5-3 m with background (100 m) and NaN pixels, K, (steps, 4, 4) random
    poses, and a box cropping part of the view: each step holds a different number of points."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.5, 3.0, (steps, size, size)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 100.0
    depth[rng.random(depth.shape) < 0.05] = np.nan
    f = size / 2
    k = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1]])
    ext = np.tile(np.eye(4), (steps, 1, 1))
    ext[:, :3, 3] = rng.uniform(-0.2, 0.2, (steps, 3))
    return depth, k, ext, (-1.5, -1.5, 0.8, 1.5, 1.0, 2.8)


def box_points(depth, k, ext, spec) -> np.ndarray:
    """(M, 3) float64: the world points of one (H, W) depth image inside ``spec``'s workspace box."""
    world = pointcloud.back_project(np.asarray(depth)[None], k, np.asarray(ext)[None])[0]
    box = np.asarray(spec.workspace, dtype=np.float32)
    return world[np.all((world >= box[:3]) & (world <= box[3:]), axis=-1)].astype(np.float64)


def is_fps(cloud, points, rtol: float = 1e-5) -> bool:
    """Whether each point of ``cloud`` (N, 3) is, to ``rtol``, as far from the earlier ones as the farthest of
    ``points`` (M, 3) is (float64; until every point is picked: then the cloud repeats)."""
    cloud = cloud[:, :3].astype(np.float64)
    nearest = np.full(len(points), np.inf)
    for i in range(1, len(cloud)):
        nearest = np.minimum(nearest, ((points - cloud[i - 1]) ** 2).sum(-1))
        if nearest.max() == 0:
            return True
        if ((cloud[:i] - cloud[i]) ** 2).sum(-1).min() < nearest.max() * (1 - rtol):
            return False
    return True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes and one round, to check the script runs")
    ap.add_argument("--rounds", type=int, default=None, help="alternating rounds (default 5, quick 1)")
    ap.add_argument("--steps", type=int, default=None, help="steps in the stream (default 16, quick 4)")
    args = ap.parse_args()
    torch.set_num_threads(1)  # the reference's torch, as bench_policy runs it

    from cogrobot.data.synthetic import synthetic_geometry
    from cogrobot.sim.mujoco_arms import MujocoArmsConfig

    size = 16 if args.quick else MujocoArmsConfig.model_fields["image_size"].default
    n_points = 32 if args.quick else PointCloudSpec().num_points
    rounds = args.rounds or (1 if args.quick else 5)
    steps = args.steps or (4 if args.quick else 16)
    geo = synthetic_geometry(steps, size=size)
    (cam,) = geo.depth
    depth, k, ext = geo.depth[cam], geo.intrinsics[cam], geo.extrinsics[cam]
    depth16 = depth.astype(np.float16)  # as the controller rounds it
    spec = PointCloudSpec(num_points=n_points, workspace=tuple(EVERY_PIXEL))
    print(
        f"{size}x{size} depth, every pixel in the box ({size * size} points), N {n_points}, {steps} steps, "
        f"{rounds} rounds; OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, torch threads 1, "
        f"load average {' '.join(f'{v:.1f}' for v in os.getloadavg())}"
    )

    rdepth, rk, rext, rbox = random_frames(steps, size)
    rspec = PointCloudSpec(num_points=n_points, workspace=rbox)
    checks = []
    for fps in (reference_fps, None):
        with sampler(fps):
            checks.append(
                [
                    point_clouds(depth, k, ext, spec),
                    np.stack([point_cloud(depth16[t], k, ext[t], spec, step=t) for t in range(steps)]),
                    point_clouds(rdepth, rk, rext, rspec, seed=3),
                    np.stack([point_cloud(rdepth[t], rk, rext[t], rspec, seed=3, step=t) for t in range(steps)]),
                ]
            )
    names = ("scene batch", "scene float16 steps", "random batch", "random steps")
    alike = [sum(np.array_equal(a, b) for a, b in zip(ref, new)) for ref, new in zip(*checks)]
    inputs = [(depth, ext, spec), (depth16, ext, spec), (rdepth, rext, rspec), (rdepth, rext, rspec)]
    differ = [
        (j, t) for j, (ref, new) in enumerate(zip(*checks)) for t in range(steps) if not np.array_equal(ref[t], new[t])
    ]
    to_check = [(1, j, t) for j in range(4) for t in range(steps)] + [(0, j, t) for j, t in differ]
    exact = all(
        is_fps(checks[w][j][t], box_points(inputs[j][0][t], k if j < 2 else rk, inputs[j][1][t], inputs[j][2]))
        for w, j, t in to_check
    )
    print(
        f"clouds alike: {', '.join(f'{n} {a}/{steps}' for n, a in zip(names, alike))}; exact FPS, every "
        f"cloud of this tree and the reference's where they differ ({len(differ)}): {'yes' if exact else 'NO'}"
    )

    step = [0]

    def observation():  # round-robin over the stream's steps
        t = step[0] % steps
        step[0] += 1
        point_cloud(depth16[t], k, ext[t], spec, step=t)

    def nosync():
        pass

    rows = {"observation": {"ref": [], "new": []}, "dataset": {"ref": [], "new": []}}
    for r in range(rounds):
        for which in ("ref", "new") if r % 2 == 0 else ("new", "ref"):
            with sampler(reference_fps if which == "ref" else None):
                observation()  # warm-up
                step[0] = 0
                wall, cpu = timed(observation, steps, nosync, warmup=0)
                rows["observation"][which].append((cpu, wall))
                wall, cpu = timed(lambda: point_clouds(depth, k, ext, spec), 1, nosync, warmup=0)
                rows["dataset"][which].append((cpu / steps, wall / steps))

    head = " ".join(f"{h:>8}" for h in ("ref cpu", "new cpu", "ref/new"))
    print(f"\n{'ms per step':<14} {head} {'min-max':>11}   {'ref wall':>8} {'new wall':>8}")
    for name, row in rows.items():
        ratios = [a[0] / b[0] for a, b in zip(row["ref"], row["new"])]
        med = {w: [statistics.median(x[j] for x in row[w]) * 1e3 for j in (0, 1)] for w in row}
        print(
            f"{name:<14} {med['ref'][0]:8.2f} {med['new'][0]:8.2f} {statistics.median(ratios):7.2f}x "
            f"{min(ratios):5.2f}-{max(ratios):<5.2f}   {med['ref'][1]:8.2f} {med['new'][1]:8.2f}"
        )
    if not exact:
        raise SystemExit("a cloud is not farthest-point sampled")


if __name__ == "__main__":
    main()
