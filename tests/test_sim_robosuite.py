"""The robosuite simulator: seeded resets, upright frames, absolute joint-position control, the scripted experts."""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from cogrobot.core.errors import ConfigError
from cogrobot.plugins.sim_robosuite import RobosuiteSim
from cogrobot.sim.demos import run_expert


@pytest.fixture(scope="module")
def sim():
    s = RobosuiteSim({"image_size": 48, "horizon": 300})
    yield s
    s.close()


def test_same_seed_same_state(sim):
    a, b = sim.reset(5), sim.reset(5)
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.qpos, b.qpos)
    pot5 = sim.env.sim.data.qpos[-7:].copy()
    sim.reset(6)
    assert np.abs(sim.env.sim.data.qpos[-7:] - pot5).max() > 1e-4
    assert a.qpos.shape == (16,) and sim.layout.dim == 16 and a.image.shape == (48, 48, 3)


def test_a_second_environment_closed_beside_it_leaves_its_frames_alone(sim):
    """Two robosuite simulators in one process: closing one must not spoil the other's renderer."""
    import gc

    before = sim.reset(5).image
    other = RobosuiteSim({"image_size": 32, "horizon": 10})
    assert other.reset(5).image.shape == (32, 32, 3)
    np.testing.assert_array_equal(sim.reset(5).image, before)  # ours is the current GL context now
    other.close()
    del other
    gc.collect()
    np.testing.assert_array_equal(sim.reset(5).image, before)
    unrendered = sim.env._observables  # nothing but the camera is computed: robosuite's other observables are off
    assert [n for n, o in unrendered.items() if o.is_enabled()] == [f"{sim.config.camera}_image"]


def test_frames_are_upright_and_not_blank(sim):
    """Raising the robots' grippers must move the bright gripper pixels up the image."""
    obs = sim.reset(0)
    assert obs.image.std() > 10 and len(np.unique(obs.image.reshape(-1, 3), axis=0)) > 20
    import mujoco

    m, d = sim.model, sim.data
    table = m.site("table_top").id
    cam = m.camera(sim.config.camera).id
    # project a point above the table and one far above it through the camera: higher in the world = smaller row
    rows = []
    for dz in (0.0, 0.5):
        p = d.site_xpos[table] + [0, 0, dz]
        rel = d.cam_xmat[cam].reshape(3, 3).T @ (p - d.cam_xpos[cam])  # camera frame: x right, y up, -z forward
        rows.append(-rel[1] / -rel[2])
    assert rows[1] < rows[0]
    # and the pixels agree: paint the table top's geom red and find it in the lower half of the frame
    geom = [i for i in range(m.ngeom) if m.geom(i).name == "table_visual"][0]
    old = m.geom_rgba[geom].copy()
    m.geom_rgba[geom] = [1, 0, 0, 1]
    m.geom_matid[geom], matid = -1, m.geom_matid[geom]
    try:
        mujoco.mj_forward(m, d)
        img = sim.env._get_observations(force_update=True)[f"{sim.config.camera}_image"].astype(int)
    finally:
        m.geom_rgba[geom], m.geom_matid[geom] = old, matid
    red = (img[..., 0] > 150) & (img[..., 1] < 80) & (img[..., 2] < 80)
    assert red.sum() > 10
    assert np.argwhere(red)[:, 0].mean() > img.shape[0] / 2, "the table is in the upper half: image upside down"


def test_absolute_joint_targets_are_tracked(sim):
    obs = sim.reset(0)
    target = obs.qpos.copy()
    target[0] += 0.3
    target[8 + 3] += 0.2
    for _ in range(30):
        obs = sim.step(target)
    assert abs(obs.qpos[0] - target[0]) < 0.03 and abs(obs.qpos[11] - target[11]) < 0.03
    with pytest.raises(ValueError, match=r"\(16,\)"):
        sim.step(np.zeros(14))


def test_two_arm_lift_expert_succeeds(sim):
    assert not (sim.reset(0) and sim.success())
    roll = run_expert(sim, 0)
    assert roll.success, roll.reason
    ep = roll.episode
    ep.validate()
    assert ep.action.shape == (roll.steps, 16) and ep.embodiment == "panda-pair" and ep.fps == 20
    assert ep.attrs["task"] == "two-arm-lift" and "pot" in ep.instruction


def test_bad_robot_lists_valid_ones():
    with pytest.raises(ConfigError, match="valid robots: .*Panda"):
        RobosuiteSim({"robots": ["Panda", "R2D2"]})
    with pytest.raises(ConfigError, match="two-arm-lift"):
        RobosuiteSim({"task": "one-arm-lift"})


def _expert_rollouts(task: str, seeds) -> list:
    s = RobosuiteSim({"task": task, "render": False})
    try:
        return [run_expert(s, seed) for seed in seeds]
    finally:
        s.close()


@pytest.mark.parametrize("task", ["two-arm-handover", "two-arm-transport"])
def test_handover_and_transport_experts_succeed(task):
    (roll,) = _expert_rollouts(task, [0])
    assert roll.success, roll.reason
    ep = roll.episode
    ep.validate()
    assert ep.action.shape == (roll.steps, 16) and roll.steps < 400  # within the default horizon
    assert ep.attrs["task"] == task


@pytest.mark.slow
@pytest.mark.parametrize("task", ["two-arm-handover", "two-arm-transport"])
def test_handover_and_transport_experts_succeed_on_most_seeds(task):
    rolls = _expert_rollouts(task, range(1, 9))
    assert sum(r.success for r in rolls) >= 7, [(r.seed, r.reason) for r in rolls if not r.success]


def test_task_without_expert_says_which_tasks_have_one(monkeypatch):
    from cogrobot.sim import robosuite_experts

    monkeypatch.delitem(robosuite_experts.EXPERTS, "two-arm-transport")
    s = RobosuiteSim({"task": "two-arm-transport", "render": False, "horizon": 5})
    try:
        obs = s.reset(0)
        assert obs.qpos.shape == (16,) and s.success() is False
        with pytest.raises(ConfigError, match="no scripted expert for task 'two-arm-transport'.*two-arm-lift"):
            s.expert()
    finally:
        s.close()


def _scene_triangles(sim) -> int:
    """Mesh triangles in the scene robosuite last drew (each visible mesh geom's mesh)."""
    import mujoco

    m, scn = sim.model, sim.env.sim._render_context_offscreen.scn
    return sum(
        int(m.mesh_facenum[m.geom_dataid[g.objid]])
        for g in scn.geoms[: scn.ngeom]
        if g.type == mujoco.mjtGeom.mjGEOM_MESH and g.objtype == mujoco.mjtObj.mjOBJ_GEOM
    )


def test_fast_render_quality_changes_the_pixels_not_the_physics_nor_the_bodies_they_show():
    """render_quality fast (decimated visual meshes, no floor reflection) against full: the expert's states are
    bit-identical, the collision model is the same, the frame looks alike and geometry() maps its pixels to the
    same bodies."""
    import mujoco

    sims = {q: RobosuiteSim({"render_quality": q, "image_size": 64, "horizon": 60}) for q in ("full", "fast")}
    try:
        full, fast = sims["full"], sims["fast"]
        assert full.fast_meshes == 0 and fast.fast_meshes >= 40  # 21 files, most used by both robots
        m0, m1 = full.model, fast.model
        collides = (m0.geom_contype | m0.geom_conaffinity) > 0
        assert collides.sum() > 20 and np.array_equal(collides, (m1.geom_contype | m1.geom_conaffinity) > 0)
        for name in ("body_mass", "body_inertia", "body_ipos", "body_iquat", "body_pos", "body_quat", "dof_armature"):
            np.testing.assert_array_equal(getattr(m0, name), getattr(m1, name), err_msg=name)
        for name in ("geom_size", "geom_pos", "geom_quat", "geom_rbound", "geom_friction", "geom_dataid"):
            np.testing.assert_array_equal(getattr(m0, name)[collides], getattr(m1, name)[collides], err_msg=name)
        flag = mujoco.mjtRndFlag.mjRND_REFLECTION
        for seed in (0, 3):
            states, frames = {}, {}
            for q, s in sims.items():
                obs = s.reset(seed)
                expert = s.expert()
                expert.reset(s)
                states[q], frames[q] = [np.r_[s.data.qpos, s.data.qvel]], [obs.image]
                for _ in range(25):
                    obs = s.step(expert.act(obs))
                    states[q].append(np.r_[s.data.qpos, s.data.qvel])
                    frames[q].append(obs.image)
            # after resets too: one pass (fast) or two (full)
            assert full.env.sim._render_context_offscreen.scn.flags[flag] == 1
            assert fast.env.sim._render_context_offscreen.scn.flags[flag] == 0
            np.testing.assert_array_equal(np.stack(states["full"]), np.stack(states["fast"]))
            diff = np.abs(np.stack(frames["full"]).astype(int) - np.stack(frames["fast"]).astype(int))
            assert 0 < diff.mean() < 6, diff.mean()  # measured: 2.7-2.9 of 255
        assert _scene_triangles(fast) * 4 < _scene_triangles(full)  # 75,252 against 335,752 (and one pass, not two)
        g0, g1 = full.geometry().cameras["frontview"], fast.geometry().cameras["frontview"]
        assert (g0.body == g1.body).mean() > 0.97  # measured: 0.995; the rest at silhouettes
        same = (g0.body == g1.body) & (g0.body >= 0)
        assert np.median(np.abs(g0.depth - g1.depth)[same]) < 0.005
        shown = [set(b for b, n in zip(*np.unique(g.body, return_counts=True)) if n >= 4) for g in (g0, g1)]
        assert shown[0] == shown[1], shown
    finally:
        for s in sims.values():
            s.close()


def test_fast_meshes_are_the_manifests_and_a_missing_or_corrupt_one_is_named(tmp_path):
    """The shipped meshes are those manifest.json lists (with their source, robosuite version and ratio); a
    missing or altered file, or an unreadable manifest, is a one-line error naming it."""
    import json
    import shutil

    import robosuite

    from cogrobot.core.errors import PluginError
    from cogrobot.plugins.sim_robosuite import FAST_MESHES, fast_mesh_files

    manifest = json.loads((FAST_MESHES / "manifest.json").read_text())
    assert manifest["robosuite"] == robosuite.__version__
    files = fast_mesh_files()
    assert sorted(files.values()) == sorted(FAST_MESHES.rglob("*.obj")) and len(files) == 21
    for rel, entry in manifest["meshes"].items():
        assert (Path(robosuite.__file__).parent / "models" / "assets" / rel).is_file()
        assert entry["ratio"] == round(entry["fast_faces"] / entry["faces"], 4) < 0.6
    for damage in ("missing", "corrupt", "manifest"):
        folder = tmp_path / damage
        shutil.copytree(FAST_MESHES, folder)
        victim = folder / "robots/panda/obj_meshes/link1_vis/link1_vis.obj"
        if damage == "missing":
            victim.unlink()
        elif damage == "corrupt":
            victim.write_text(victim.read_text()[:1000])
        else:
            victim = folder / "manifest.json"
            victim.write_text("{")
        with pytest.raises(PluginError, match=damage if damage != "manifest" else "cannot read") as err:
            fast_mesh_files(folder)
        assert str(victim) in str(err.value) and "\n" not in str(err.value)


def test_render_quality_is_part_of_the_demonstrations_cache_key():
    """cogrobot run keys its episodes stage by the resolved simulator config: the default (fast) is written
    into it, so demos made in full (or before the field existed) are not reused for fast."""
    from cogrobot.assembler import Assembler
    from cogrobot.config import load_config
    from cogrobot.experiment.pipeline import stage_key
    from cogrobot.experiment.stages import default_stages
    from cogrobot.registry import get_registry

    (episodes,) = [s for s in default_stages() if s.name == "episodes"]

    def key(*sets):
        assembler = Assembler(load_config(None, {"simulator": "robosuite"}, list(sets)), get_registry())
        assert assembler.config.simulator.params["render_quality"] in ("fast", "full")
        return stage_key(assembler.config, episodes, "", episodes.fingerprint(assembler))

    assert key() == key("simulator.render_quality=fast") != key("simulator.render_quality=full")
