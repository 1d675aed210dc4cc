"""Scene geometry from both simulators and the exact flow computed from it, at 64 px.

(a) a known rigid motion of an object gives the analytic flow; (b) warping frame i back to frame 0
with the exact flow reproduces frame 0 clearly better than DIS; (c) out-of-view and occluded
pixels are marked; plus the renderer-level checks (depth and ids agree with MuJoCo's and
robosuite's own renders, cameras with robosuite's camera_utils) and the recorded demonstration.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from cogrobot.core.types import EpisodeGeometry
from cogrobot.data.exact_flow import geometry_flow

S = 64
STEPS = 32  # 16 targets at the clips' frame interval of 2


class _Scene:
    """One simulator at 64 px, a helper to move its object, and a 32-step expert rollout with geometry."""

    def __init__(self, name):
        self.name = name
        if name == "aloha":
            from cogrobot.plugins.sim_aloha import AlohaSim

            self.sim, self.cam, self.object = AlohaSim({"image_size": S}), "front", "box"
        else:
            from cogrobot.plugins.sim_robosuite import RobosuiteSim

            self.sim, self.cam, self.object = RobosuiteSim({"image_size": S}), "frontview", "pot_root"
        m = self.sim.model
        body = m.body(self.object).id
        self.qadr = int(m.jnt_qposadr[m.body_jntadr[body]])  # the object's free joint: xyz, then a quaternion
        self.body = body
        obs = self.sim.reset(0)
        expert = self.sim.expert()
        expert.reset(self.sim)
        self.frames, scenes = [obs.image], [self.sim.geometry()]
        for _ in range(STEPS):
            obs = self.sim.step(expert.act(obs))
            self.frames.append(obs.image)
            scenes.append(self.sim.geometry())
        self.frames = np.stack(self.frames)
        self.rollout = EpisodeGeometry.stack(scenes[::2])

    def forward(self):
        import mujoco

        mujoco.mj_forward(self.sim.model, self.sim.data)

    def moved(self, shift):
        """Geometry with the object at rest and with it shifted by ``shift`` (world metres), as a 2-step stack."""
        self.sim.reset(1)
        self.forward()
        before = self.sim.geometry()
        self.sim.data.qpos[self.qadr : self.qadr + 3] += shift
        self.forward()
        after = self.sim.geometry()
        return EpisodeGeometry.stack([before, after])


@pytest.fixture(scope="module", params=["aloha", "robosuite"])
def scene(request):
    s = _Scene(request.param)
    yield s
    s.sim.close()


def test_geometry_agrees_with_the_renderers_and_camera_utils(scene):
    sim = scene.sim
    sim.reset(0)
    g = sim.geometry()
    cam = g.cameras[scene.cam]
    assert cam.depth.shape == (S, S) and cam.depth.dtype == np.float32 and cam.body.dtype == np.int16
    assert g.body_pose.shape == (sim.model.nbody, 3, 4) and len(g.body_names) == sim.model.nbody
    assert (cam.body == scene.body).sum() > 4 and cam.depth.min() > 0.1
    assert sim.has_geometry
    if scene.name == "aloha":  # mujoco.Renderer's own depth render (reversed Z) gives the same metres
        r = sim._renderer
        r.enable_depth_rendering()
        r.update_scene(sim.data, camera=scene.cam)
        depth = r.render().copy()
        r.disable_depth_rendering()
        np.testing.assert_allclose(cam.depth, depth, atol=1e-5)
    else:  # robosuite's depth (classic Z), intrinsics (cx = W / 2: half a pixel off ours) and extrinsics
        from robosuite.utils import camera_utils as cu

        rs = sim.env.sim
        _, raw = rs.render(camera_name=scene.cam, width=S, height=S, depth=True)
        np.testing.assert_allclose(cam.depth, cu.get_real_depth_map(rs, raw[::-1]), atol=1e-3)
        k = cu.get_camera_intrinsic_matrix(rs, scene.cam, S, S)
        np.testing.assert_allclose(cam.intrinsics, k - [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]], atol=1e-9)
        np.testing.assert_allclose(cam.extrinsics, cu.get_camera_extrinsic_matrix(rs, scene.cam), atol=1e-9)
    # the object's origin projects inside its own pixels
    k, ext = cam.intrinsics, cam.extrinsics
    p = np.linalg.inv(ext) @ np.r_[g.body_pose[scene.body][:, 3], 1]
    x, y = (k @ p[:3])[:2] / p[2]
    ys, xs = np.nonzero(cam.body == scene.body)
    assert xs.min() - 1 <= x <= xs.max() + 1 and ys.min() - 1 <= y <= ys.max() + 1


def test_rigid_translation_gives_the_analytic_flow(scene):
    """(a) Moving the object t metres along the camera's x axis moves its pixels f * t / z, nothing else."""
    g0 = scene.sim.geometry()
    cam = g0.cameras[scene.cam]
    geo = scene.moved(cam.extrinsics[:3, 0] * 0.03)
    ex = geometry_flow(geo)
    body, depth = geo.body[scene.cam][0], geo.depth[scene.cam][0].astype(np.float64)
    fx = geo.intrinsics[scene.cam][0, 0]
    obj = body == scene.body
    np.testing.assert_allclose(ex.flow[0, ..., 0][obj], fx * 0.03 / depth[obj], atol=1e-3)
    np.testing.assert_allclose(ex.flow[0, ..., 1][obj], 0, atol=1e-3)
    assert np.abs(ex.flow[0][~obj]).max() < 1e-3
    # the renderer agrees: where the object's pixels land, frame 1 shows the object (edges aside)
    xs, ys = np.meshgrid(np.arange(S), np.arange(S))
    u = np.rint(xs + ex.flow[0, ..., 0]).astype(int).clip(0, S - 1)
    v = np.rint(ys + ex.flow[0, ..., 1]).astype(int).clip(0, S - 1)
    assert (geo.body[scene.cam][1][v, u][obj] == scene.body).mean() > 0.9


def test_out_of_view_and_occluded_pixels_are_marked(scene):
    """(c) Pushed 3 m sideways the object leaves the image; pushed 0.5 m along its view ray it sinks under the table."""
    sim = scene.sim
    sim.reset(1)
    scene.forward()
    cam = sim.geometry().cameras[scene.cam]
    ray = sim.data.xpos[scene.body] - cam.extrinsics[:3, 3]
    geo = scene.moved(cam.extrinsics[:3, 0] * 3.0)
    ex = geometry_flow(geo)
    obj = geo.body[scene.cam][0] == scene.body
    assert ex.out_of_view[0][obj].all() and ex.valid[0][~obj].mean() > 0.97

    geo = scene.moved(ray / np.linalg.norm(ray) * 0.5)
    ex = geometry_flow(geo)
    assert ex.occluded[0][obj].mean() > 0.7 and not ex.out_of_view[0][obj].any()
    # the flags agree with the renderer: frame 1 shows another body where an occluded point projects
    # (judged where the four pixels around the projection show one body; across a depth edge a
    # point counts as visible, see cogrobot.data.exact_flow)
    xs, ys = np.meshgrid(np.arange(S), np.arange(S))
    uf, vf = xs + ex.flow[0, ..., 0], ys + ex.flow[0, ..., 1]
    b1 = geo.body[scene.cam][1]
    around = [
        b1[np.clip(np.floor(vf) + dy, 0, S - 1).astype(int), np.clip(np.floor(uf) + dx, 0, S - 1).astype(int)]
        for dy in (0, 1)
        for dx in (0, 1)
    ]
    clear = obj & np.all([a == around[0] for a in around], axis=0)
    assert clear.sum() > 0.5 * obj.sum()
    np.testing.assert_array_equal(ex.occluded[0][clear], (around[0] != scene.body)[clear])
    # what was around or behind the object is seen in both frames: no false occlusions
    assert ex.occluded[0][~obj].mean() < 0.01 and ex.valid[0][~obj].mean() > 0.97


def test_a_still_scene_has_zero_flow_and_no_occlusion(scene):
    scene.sim.reset(2)
    scene.forward()
    g = scene.sim.geometry()
    ex = geometry_flow(EpisodeGeometry.stack([g, g, g]))
    assert np.abs(ex.flow).max() < 1e-3 and ex.valid.all()


def _photometric(frames, flows, masks):
    import cv2

    xs, ys = np.meshgrid(np.arange(S, dtype=np.float32), np.arange(S, dtype=np.float32))
    err = []
    for i, (flow, mask) in enumerate(zip(flows, masks)):
        back = cv2.remap(
            frames[i + 1], xs + flow[..., 0], ys + flow[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        err.append(np.abs(back.astype(np.float32) - frames[0]).mean(-1)[mask])
    return float(np.concatenate(err).mean())


def test_exact_flow_warps_frame_i_back_to_frame_0_better_than_dis(scene):
    """(b) On the valid pixels, and on the valid pixels that move, the exact warp beats DIS by a clear margin."""
    from cogrobot.plugins.flow_opencv import DISFlow

    frames = scene.frames[::2]
    ex = geometry_flow(scene.rollout)
    dis = DISFlow().from_first(frames)
    moving = ex.valid & (np.linalg.norm(ex.flow, axis=-1) > 0.5)
    assert moving.mean() > 0.01  # the arms do move
    exact_all, dis_all = _photometric(frames, ex.flow, ex.valid), _photometric(frames, dis, ex.valid)
    exact_mov, dis_mov = _photometric(frames, ex.flow, moving), _photometric(frames, dis, moving)
    zero_mov = _photometric(frames, np.zeros_like(dis), moving)
    # measured at 64 px: aloha 1.4 vs 2.6 (valid), 33 vs 48 (moving); robosuite 2.6 vs 3.7, 31 vs 41
    assert exact_all < 0.85 * dis_all, (exact_all, dis_all)
    assert exact_mov < 0.85 * dis_mov < 0.85 * zero_mov, (exact_mov, dis_mov, zero_mov)
    # and where the exact flow sends a moving pixel, frame i shows another body far less often
    xs, ys = np.meshgrid(np.arange(S), np.arange(S))
    body = scene.rollout.body[scene.cam]

    def same_body(flow):
        u = np.rint(xs + flow[..., 0]).astype(int).clip(0, S - 1)
        v = np.rint(ys + flow[..., 1]).astype(int).clip(0, S - 1)
        hit = np.stack([body[i + 1][v[i], u[i]] for i in range(len(flow))]) == body[0]
        return hit[moving].mean()

    assert 1 - same_body(ex.flow) < 0.7 * (1 - same_body(dis))  # misses: aloha 22% vs 61%, robosuite 10% vs 18%


def test_demos_with_geometry_store_it_beside_a_loadable_episode(tmp_path):
    from click.testing import CliRunner

    from cogrobot.cli import main
    from cogrobot.data.episodes import read_episode
    from cogrobot.data.exact_flow import clip_exact_flow
    from cogrobot.data.geometry import has_geometry, read_geometry

    args = ["sim", "demos", "--sim", "aloha", "--episodes", "1", "--first-seed", "4", "--image-size", "32"]
    res = CliRunner().invoke(main, [*args, "--geometry", "--out", str(tmp_path / "geo")])
    assert res.exit_code == 0, res.output
    path = tmp_path / "geo/episode_0000.hdf5"
    ep, geo = read_episode(path), read_geometry(path, "front")
    assert has_geometry(path, "front") and len(geo) == len(ep) and geo.depth["front"].shape[1:] == (32, 32)
    flow, valid = clip_exact_flow(path, "front", 2 * np.arange(17), 16)
    assert flow.shape == (16, 16, 16, 2) and valid.mean() > 0.9


def test_a_simulator_without_geometry_is_refused_up_front(tmp_path):
    from cogrobot.core.errors import ConfigError
    from cogrobot.plugins.sim_aloha import AlohaSim
    from cogrobot.sim.demos import generate_demos

    class NoGeometry(AlohaSim):
        name = "aloha-no-geometry-test"
        has_geometry = False

    sim = NoGeometry({"image_size": 16})
    try:
        with pytest.raises(ConfigError, match="does not provide scene geometry"):
            generate_demos(sim, 1, tmp_path, progress=False, geometry=True)
    finally:
        sim.close()
