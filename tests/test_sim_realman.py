"""The realman simulator: its arms are the realman embodiment's, seeded resets, control, success, experts, stability."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest
import torch

from cogrobot.core.errors import ConfigError
from cogrobot.plugins.embodiment_realman import RealmanEmbodiment
from cogrobot.plugins.sim_realman import LIFT_HEIGHT, PULL_DISTANCE, RealmanSim
from cogrobot.sim import realman_scene as scene
from cogrobot.sim.demos import run_expert
from cogrobot.sim.stability import KINDS, Limits, random_action_episodes, random_episode


@pytest.fixture(scope="module")
def sim():
    s = RealmanSim({"image_size": 48})
    yield s
    s.close()


def _set_arm(sim, side, q):
    sim.data.qpos[sim._qadr[side]] = q
    mujoco.mj_kinematics(sim.model, sim.data)


def _site(sim, name):
    sid = sim.model.site(name).id
    return sim.data.site_xpos[sid].copy(), sim.data.site_xmat[sid].reshape(3, 3).copy()


@pytest.mark.parametrize("tool_offset, site", [(0.0, "flange"), (scene.GRIP_OFFSET, "ee")])
def test_embodiment_fk_is_the_simulated_site_pose(sim, tool_offset, site):
    """The default realman embodiment (bases, frames, tool) speaks the simulator's world poses."""
    emb = RealmanEmbodiment({"tool_offset": tool_offset})
    lo, hi = emb.limits()
    rng = np.random.default_rng(0)
    for side, part in (("left", "left_arm"), ("right", "right_arm")):
        sl = emb.layout.slices()[part]
        q = rng.uniform(lo[sl], hi[sl], size=(20, 7))
        fk = emb.fk(side, torch.as_tensor(q, dtype=torch.float32)).numpy()
        for qi, pose in zip(q, fk):
            _set_arm(sim, side, qi)
            pos, rot = _site(sim, f"cogrobot_{side}_{site}")
            np.testing.assert_allclose(pose[:3, 3], pos, atol=2e-5)
            np.testing.assert_allclose(pose[:3, :3], rot, atol=2e-5)


def test_joint_limits_layout_and_masses_are_the_embodiments(sim):
    emb = RealmanEmbodiment()
    lo, hi = emb.limits()
    m = sim.model
    for side, part in (("left", "left_arm"), ("right", "right_arm")):
        ids = [m.joint(n).id for n in sim.joint_names(side)]
        sl = emb.layout.slices()[part]
        np.testing.assert_allclose(m.jnt_range[ids, 0], lo[sl], atol=1e-5)
        np.testing.assert_allclose(m.jnt_range[ids, 1], hi[sl], atol=1e-5)
        links = [m.body(f"{side}/link{i}").id for i in range(1, 8)]
        expected = np.array(scene.LINK_MASS) + np.array([0] * 6 + [scene.PALM_MASS])  # link7 carries the palm
        np.testing.assert_allclose(m.body_mass[links], expected, rtol=1e-6)
        inertia = m.body_inertia[links]
        assert (inertia > 1e-5).all() and (inertia.sum(1) - 2 * inertia.max(1) >= -1e-9).all()  # triangle rule
    assert sim.layout.dim == emb.layout.dim == 16 and sim.embodiment == "realman"
    obs = sim.reset(0)
    assert obs.qpos.shape == (16,) and obs.image.shape == (48, 48, 3) and sim.control_hz == 50


def test_same_seed_same_state_and_seeds_differ():
    for task, body in (("lift-bag", "bag"), ("pull-box", "box")):
        s = RealmanSim({"task": task, "image_size": 32})
        try:
            a, b = s.reset(4), s.reset(4)
            np.testing.assert_array_equal(a.image, b.image)
            np.testing.assert_array_equal(a.qpos, b.qpos)
            p4 = s.reset(4) and s.data.xpos[s.model.body(body).id].copy()
            p5 = s.reset(5) and s.data.xpos[s.model.body(body).id].copy()
            assert np.abs(p4 - p5).max() > 1e-3 and a.image.std() > 10
        finally:
            s.close()


def test_frames_are_upright(sim):
    sim.reset(0)
    bag = sim._free

    def blue_row(img):
        img = img.astype(int)
        mask = (img[..., 2] > 110) & (img[..., 0] < 80)
        assert mask.sum() > 5, "no bag pixels"
        return np.argwhere(mask)[:, 0].mean()

    low = blue_row(sim._observation().image)
    sim.data.qpos[bag + 2] += 0.25
    mujoco.mj_forward(sim.model, sim.data)
    assert blue_row(sim._observation().image) < low - 2  # lifted: higher up the image


def test_joint_targets_are_tracked_and_grippers_open_and_close(sim):
    obs = sim.reset(0)
    target = obs.qpos.copy()
    target[0] += 0.3
    target[8 + 3] -= 0.3
    target[7] = 0.0
    for _ in range(50):
        obs = sim.step(target)
    assert abs(obs.qpos[0] - target[0]) < 0.02 and abs(obs.qpos[11] - target[11]) < 0.02
    assert obs.qpos[7] < 0.05 and obs.qpos[15] > 0.95
    with pytest.raises(ValueError, match=r"\(16,\)"):
        sim.step(np.zeros(14))


def test_unstable_simulation_ends_the_episode(sim):
    obs = sim.reset(0)
    sim.data.qvel[:] = np.nan
    obs = sim.step(obs.qpos)
    assert sim.failure and "unstable" in sim.failure and sim.success() is False
    sim.reset(0)
    assert sim.failure is None


def test_success_needs_the_lift_and_both_grippers(sim):
    sim.reset(0)
    assert not sim.success()
    sim.data.qpos[sim._free + 2] += LIFT_HEIGHT + 0.05  # lifted, but nobody holds it
    mujoco.mj_forward(sim.model, sim.data)
    assert not sim.success() and not sim.holding("left")


def _place_rope(s, x: float, z: float = scene.TABLE_TOP + scene.KNOB) -> None:
    """Lay pull-box's rope straight along y, its centre line at world x and height z (default: on the table, at
    the height of the box's lower half)."""
    m = s.model
    rope = m.jnt_qposadr[m.joint("rope").id]
    half = scene.ROPE_LENGTH / 2 - scene.KNOB
    s.data.qpos[rope : rope + 7] = [x, s.data.qpos[s._free + 1] + half, z, 1, 0, 0, 0]
    for k in range(scene.ROPE_SEGMENTS):
        adr = m.jnt_qposadr[m.joint(f"rope/seg{k}").id]
        s.data.qpos[adr : adr + 4] = [1, 0, 0, 0]


def test_pull_box_success_is_the_box_moved_towards_the_robot_by_the_rope_behind_it():
    s = RealmanSim({"task": "pull-box", "render": False})
    try:
        s.reset(0)
        assert not s.success() and not s.rope_behind_box()  # the rope starts in front of the box
        f, x0 = s._free, s.data.qpos[s._free]
        s.data.qpos[f + 3 : f + 7] = [1, 0, 0, 0]  # square to the rope
        touching = scene.BOX[0] + scene.ROPE_RADIUS * 0.5  # the rope's axis this far from the box's centre
        for dx, rope_at, solved in (
            (0.5, +1, False),  # away from the robot
            (-0.5, +1, False),  # not far enough
            (-1.2, +1, True),  # far enough, the rope behind the box
            (-1.2, None, False),  # far enough, the rope nowhere near: pushed or dragged, not pulled
            (-1.2, -1, False),  # far enough, the rope touching its front face
        ):
            s.data.qpos[f] = x0 + dx * PULL_DISTANCE
            _place_rope(s, s.data.qpos[f] + (rope_at * touching if rope_at else -0.3))
            mujoco.mj_forward(s.model, s.data)
            assert s.success() is solved, (dx, rope_at)
            assert s.rope_behind_box() is (rope_at == 1), (dx, rope_at)
        # far enough, the rope lying across the box's top behind its centre: dragged with the rope on it
        on_top = scene.TABLE_TOP + 2 * scene.BOX[2] + scene.ROPE_RADIUS * 0.5
        _place_rope(s, s.data.qpos[f] + 0.6 * scene.BOX[0], on_top)
        mujoco.mj_forward(s.model, s.data)
        pairs = [{int(c.geom1), int(c.geom2)} for c in s.data.contact[: s.data.ncon]]
        assert any(p & s._rope_geoms and p & s._object_geoms for p in pairs)  # the rope does touch the box
        assert not s.rope_behind_box() and not s.success()
    finally:
        s.close()


@pytest.mark.parametrize("task", ["lift-bag", "pull-box"])
def test_expert_succeeds_and_records_the_layout(task):
    s = RealmanSim({"task": task, "image_size": 32})
    try:
        roll = run_expert(s, 0)
        held = [s.holding(side) for side in scene.SIDES]
    finally:
        s.close()
    assert roll.success, roll.reason
    ep = roll.episode
    ep.validate()
    assert ep.action.shape == (roll.steps, 16) and ep.embodiment == "realman" and ep.fps == 50
    assert ep.action[:, 7].min() == 0.0 and ep.action[:, 7].max() == 1.0  # the gripper closes and opens
    if task == "lift-bag":
        assert all(held)


def test_random_actions_stay_finite_and_contacts_bounded():
    s = RealmanSim({"task": "lift-bag", "render": False})
    try:
        res = random_action_episodes(s, len(KINDS), 60)
    finally:
        s.close()
    assert res["failed"] == 0, res["failures"]
    assert res["by_kind"] == {k: 1 for k in KINDS}
    assert 0 < res["max_penetration"] < Limits().max_penetration and res["max_body_speed"] < Limits().max_speed


def test_stability_check_catches_an_explosion():
    s = RealmanSim({"task": "lift-bag", "render": False})
    reset = s.reset

    def kicked_reset(seed):  # the bag leaves the reset at 20 m/s, as after a blown-up contact
        obs = reset(seed)
        dof = s.model.jnt_dofadr[s.model.joint("bag").id]
        s.data.qvel[dof + 2] = 20.0
        return obs

    s.reset = kicked_reset
    try:
        res = random_action_episodes(s, 1, 5)
    finally:
        s.close()
    assert res["failed"] == 1 and "exploding contact at step 1: a free body at" in res["failures"][0]


def test_geometry_projects_the_bag_onto_its_pixels(sim):
    sim.reset(0)
    geo = sim.geometry()
    cam = geo.cameras["front"]
    bag = sim.model.body("bag").id
    assert geo.body_names[bag] == "bag" and cam.depth.shape == cam.body.shape == (48, 48)
    top = np.append(sim.data.xpos[bag] + [0, 0, scene.BAG[2]], 1.0)  # middle of the bag's top face
    x, y, z = (np.linalg.inv(cam.extrinsics) @ top)[:3]
    u, v = (cam.intrinsics @ [x / z, y / z, 1.0])[:2]
    assert cam.body[round(v), round(u)] == bag
    assert abs(cam.depth[round(v), round(u)] - z) < 0.03


def test_extra_cameras_render_into_views():
    s = RealmanSim({"image_size": 32, "extra_cameras": ["left_wrist", "top"]})
    try:
        obs = s.reset(0)
    finally:
        s.close()
    assert list(obs.views) == ["left_wrist", "top"]
    assert all(v.shape == (32, 32, 3) and v.std() > 5 for v in obs.views.values())
    assert not np.array_equal(obs.views["top"], obs.image)


def test_bad_task_and_camera_are_one_line_errors():
    with pytest.raises(ConfigError, match="lift-bag"):
        RealmanSim({"task": "fold-towel"})
    with pytest.raises(ConfigError, match="valid cameras: .*left_wrist"):
        RealmanSim({"camera": "wrist", "render": False})
    with pytest.raises(ConfigError, match="extra_cameras.*unknown camera 'head'"):
        RealmanSim({"extra_cameras": ["head"], "render": False})


def test_image_size_above_the_default_framebuffer_renders():
    """The config allows up to 1024 px; MuJoCo's offscreen buffer is 640 x 480 unless the model says more."""
    s = RealmanSim({"image_size": 512})
    try:
        obs = s.reset(0)
    finally:
        s.close()
    assert obs.image.shape == (512, 512, 3) and obs.image.std() > 10


def test_geometry_of_an_unknown_camera_names_the_valid_ones(sim):
    sim.reset(0)
    with pytest.raises(ConfigError, match="simulator 'realman': geometry: unknown camera 'head'; valid cameras: .*top"):
        sim.geometry(["head"])


def test_lift_bag_success_needs_the_whole_bottom_off_the_table(monkeypatch):
    """A bag held at both handles but tilted with one end on the table is not lifted (its centre is)."""
    s = RealmanSim({"task": "lift-bag", "render": False})
    try:
        s.reset(0)
        monkeypatch.setattr(s, "holding", lambda side: True)
        f, th = s._free, np.radians(30)  # rolled about x: one end up, the other end's bottom corner on the table
        corner = scene.BAG[1] * np.sin(th) + scene.BAG[2] * np.cos(th)
        for z, quat, solved in (
            (corner, [np.cos(th / 2), np.sin(th / 2), 0, 0], False),  # centre 9 cm above "bottom" height
            (scene.BAG[2] + LIFT_HEIGHT + 0.01, [1, 0, 0, 0], True),  # level, 9 cm up
        ):
            s.data.qpos[f : f + 7] = [0.32, 0.0, scene.TABLE_TOP + z, *quat]
            mujoco.mj_forward(s.model, s.data)
            assert s.success() is solved, (z, quat)
    finally:
        s.close()


def test_pull_box_tipped_over_towards_the_robot_is_no_success():
    """Tipped over its front edge the box's centre moves 10 cm towards the robot; that is not a pull."""
    s = RealmanSim({"task": "pull-box", "render": False})
    try:
        s.reset(0)
        f, x0 = s._free, s._start_x
        s.data.qpos[f : f + 3] = [x0 - scene.BOX[0] - scene.BOX[2], s.data.qpos[f + 1], scene.TABLE_TOP + scene.BOX[0]]
        s.data.qpos[f + 3 : f + 7] = [np.cos(-np.pi / 4), 0.0, np.sin(-np.pi / 4), 0.0]  # -90 deg about y
        mujoco.mj_forward(s.model, s.data)
        assert x0 - s.data.xpos[s._object_body][0] > PULL_DISTANCE and not s.success()
    finally:
        s.close()


def test_scene_of_an_unknown_task_names_the_valid_ones():
    with pytest.raises(ConfigError, match="realman scene: unknown task 'fold-towel'; valid tasks: lift-bag, pull-box"):
        scene.build_spec("fold-towel")


def test_stability_bad_kind_or_count_names_the_argument(sim):
    with pytest.raises(ValueError, match="unknown kind 'wave'; valid kinds: noisy-expert, uniform, walk"):
        random_episode(sim, 0, 5, "wave")
    with pytest.raises(ValueError, match="steps must be at least 1, got 0"):
        random_episode(sim, 0, 0, "walk")
    with pytest.raises(ValueError, match="episodes must be at least 1, got 0"):
        random_action_episodes(sim, 0, 5)


def test_look_at_refuses_a_camera_looking_straight_down():
    from cogrobot.sim.cameras import look_at

    with pytest.raises(ValueError, match="no image x axis"):
        look_at((0.3, 0.0, 1.4), (0.3, 0.0, -0.2))
    x, y = np.array(look_at(*scene.CAMERAS["top"][:2])).reshape(2, 3)  # tilted a little: fine
    assert np.isfinite([*x, *y]).all() and abs(x @ y) < 1e-9
