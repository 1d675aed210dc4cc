"""Retargeting with known answers: wrist poses from FK of a joint trajectory are retargeted back to it.

Stated tolerances: on a non-redundant arm (planar, 3 joints) the joints come back within 2e-3 rad;
on the redundant 7-DoF realman arm the tool pose comes back within 1 mm and 0.01 rad (its joints may
move in the null space). Grippers come back within 1e-5.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pydantic import Field

from cogrobot.core import ComponentConfig, Embodiment
from cogrobot.core.errors import ConfigError
from cogrobot.core.types import ActionLayout
from cogrobot.kinematics import ArmPair, IKSettings, KinematicChain, pose_error, pose_from_xyz_rpy
from cogrobot.teleop import Retargeter, TeleopConfig, replay
from cogrobot.teleop.config import load_teleop_config, parse_teleop_config
from cogrobot.teleop.recording import HandSample
from cogrobot.teleop.sketch import SKETCH_CAMERA
from cogrobot.teleop.synthetic import recording_from_joints, wave_trajectory

PLANAR = """<robot name="p3"><link name="base"/><link name="l1"/><link name="l2"/><link name="l3"/><link name="tip"/>
<joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
  <limit lower="-2.5" upper="2.5" effort="1" velocity="1"/></joint>
<joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0.4 0 0"/><axis xyz="0 0 1"/>
  <limit lower="0.2" upper="2.5" effort="1" velocity="1"/></joint>
<joint name="j3" type="revolute"><parent link="l2"/><child link="l3"/><origin xyz="0.3 0 0"/><axis xyz="0 0 1"/>
  <limit lower="-2.5" upper="2.5" effort="1" velocity="1"/></joint>
<joint name="f" type="fixed"><parent link="l3"/><child link="tip"/><origin xyz="0.2 0 0"/></joint></robot>"""


class PlanarPair(Embodiment):
    """Two non-redundant planar 3-link arms (elbow bent one way, so IK has one answer near the seed)."""

    name = "planar-pair"

    class Config(ComponentConfig):
        tol: float = Field(1e-4, description="IK tolerance (m and rad).")

    def __init__(self, config=None):
        super().__init__(config)
        s = IKSettings(pos_tolerance=self.config.tol, rot_tolerance=self.config.tol)
        chains = {a: KinematicChain.from_urdf(PLANAR, "tip", settings=s) for a in ("left", "right")}
        base = {"left": pose_from_xyz_rpy((0, 0.5, 0), (0, 0, 0)), "right": pose_from_xyz_rpy((0, -0.5, 0), (0, 0, 0))}
        self.arms = ArmPair(chains, base, {a: np.eye(4, dtype=np.float32) for a in base})

    layout = ActionLayout(left_arm=3, right_arm=3)
    joint_names = ["l1", "l2", "l3", "lg", "r1", "r2", "r3", "rg"]

    def limits(self):
        lo, hi = self.arms.chain("left").limits()
        return self.layout.join(lo, [0], lo, [0]), self.layout.join(hi, [1], hi, [1])

    def fk(self, arm, q):
        return self.arms.fk(arm, q)

    def ik(self, arm, target, seed):
        return self.arms.ik(arm, target, seed)

    def ik_near(self, arm, target, seed, max_iterations):
        return self.arms.ik(arm, target, seed, max_iterations)


# Non-trivial device and alignment frames for both hands
CFG = TeleopConfig(
    left={"t1": {"xyz": [0.2, -0.1, 0.9], "rpy": [1.2, -0.3, 0.4]}, "t2": {"xyz": [0, 0, 0.05], "rpy": [0.5, 0, 0]}},
    right={"t1": {"xyz": [-0.3, 0.0, 0.4], "rpy": [0.0, 0.7, -1.0]}},
    max_step=0.1,
)


def planar_traj(steps: int = 60) -> np.ndarray:
    """(steps, 8) joints over one second at 60 Hz: at most ~0.04 rad per sample, under half of max_step."""
    t = np.arange(steps)[:, None] / 60.0
    arm = np.array([0.3, 1.2, -0.4]) + 0.4 * np.sin(2 * np.pi * t + np.array([0.0, 1.0, 2.0]))
    grip = 0.5 + 0.5 * np.sin(2 * np.pi * t)
    return np.concatenate([arm, grip, -arm * [1, -1, 1], 1 - grip], axis=1).astype(np.float32)


@pytest.fixture(scope="module")
def planar():
    return PlanarPair()


def test_known_trajectory_recovered_on_non_redundant_arms(planar):
    q = planar_traj(40)
    assert np.abs(np.diff(q, axis=0)).max() < CFG.max_step  # the true motion never trips the step limit
    ep, stats = replay(recording_from_joints(planar, q, CFG), planar, CFG, instruction="wave", initial_qpos=q[0])
    assert stats.rejected_step == {"left": 0, "right": 0} and stats.ik_failed == {"left": 0, "right": 0}
    np.testing.assert_allclose(ep.action, q, atol=2e-3)
    np.testing.assert_allclose(ep.qpos[1:], ep.action[:-1])  # without a simulator the arms reach each command


def test_jump_beyond_step_limit_is_rejected_and_counted(planar):
    q = planar_traj(30)
    bad = q.copy()
    bad[20, 0] += 0.5  # one glitched sample: left joint 1 jumps by 0.5 rad > max_step
    ep, stats = replay(recording_from_joints(planar, bad, CFG), planar, CFG, instruction="wave", initial_qpos=q[0])
    assert stats.rejected_step == {"left": 1, "right": 0}
    assert stats.max_rejected_step["left"] == pytest.approx(0.5, abs=0.05)  # 0.5 plus one sample of true motion
    np.testing.assert_allclose(ep.action[20, :3], ep.action[19, :3])  # the arm held
    np.testing.assert_allclose(ep.action[20, 3], q[20, 3], atol=1e-5)  # its gripper still followed the hand
    np.testing.assert_allclose(ep.action[21:], q[21:], atol=2e-3)  # and tracking resumed


def test_sustained_jump_holds_the_arm(planar):
    q = planar_traj(20)
    shifted = q.copy()
    shifted[10:, 4] += 0.6  # the right hand's target moves away for good
    ep, stats = replay(recording_from_joints(planar, shifted, CFG), planar, CFG, instruction="x", initial_qpos=q[0])
    assert stats.rejected_step["right"] == 10 and stats.rejected_step["left"] == 0
    np.testing.assert_allclose(ep.action[10:, 4:7], np.broadcast_to(ep.action[9, 4:7], (10, 3)))


def test_untracked_hand_holds_arm_and_gripper(planar):
    q = planar_traj(10)
    rec = recording_from_joints(planar, q, CFG)
    rec.samples[5].hands["left"] = None
    ep, stats = replay(rec, planar, CFG, instruction="x", initial_qpos=q[0])
    assert stats.untracked == {"left": 1, "right": 0}
    np.testing.assert_allclose(ep.action[5, :4], ep.action[4, :4])


def test_gripper_normalisation_uses_calibration(planar):
    rt = Retargeter(planar, TeleopConfig(grip_closed=0.02, grip_open=0.1))

    def pinch(d):
        return rt.gripper(HandSample(np.eye(4), np.zeros(3), np.array([d, 0.0, 0.0])))

    assert pinch(0.02) == 0.0 and pinch(0.1) == 1.0 and pinch(0.06) == pytest.approx(0.5)
    assert pinch(0.0) == 0.0 and pinch(0.5) == 1.0


def test_target_is_t1_hand_t2(planar):
    rt = Retargeter(planar, CFG)
    wrist = pose_from_xyz_rpy((0.1, 0.2, 0.3), (0.4, 0.5, 0.6)).astype(np.float64)
    expected = CFG.left.t1.matrix() @ wrist @ CFG.left.t2.matrix()
    np.testing.assert_allclose(rt.arm_target("left", HandSample(wrist, np.zeros(3), np.zeros(3))), expected)


def test_realman_known_trajectory_pose_recovered():
    from cogrobot.plugins.embodiment_realman import RealmanEmbodiment

    emb = RealmanEmbodiment()
    q = wave_trajectory(emb, 24, amplitude=0.2)
    ep, stats = replay(recording_from_joints(emb, q, CFG), emb, CFG, instruction="wave", initial_qpos=q[0])
    assert stats.executed == {"left": 24, "right": 24}
    for arm, s in (("left", slice(0, 7)), ("right", slice(8, 15))):
        pos, rot = pose_error(emb.fk(arm, torch.from_numpy(ep.action[:, s])), emb.fk(arm, torch.from_numpy(q[:, s])))
        assert float(pos.max()) < 1e-3 and float(rot.max()) < 1e-2
    np.testing.assert_allclose(ep.action[:, [7, 15]], q[:, [7, 15]], atol=1e-5)
    # no simulator: the only camera is the named, drawn sketch, and it shows the motion
    assert ep.cameras == [SKETCH_CAMERA] and "drawn" in ep.attrs["images_source"]
    frames = ep.camera()
    assert (
        frames.shape == (24, 128, 128, 3) and frames.std() > 10 and np.abs(frames[0] - frames[12].astype(int)).max() > 0
    )


def test_instruction_required_and_config_errors(planar, tmp_path):
    q = planar_traj(3)
    with pytest.raises(ConfigError, match="no instruction"):
        replay(recording_from_joints(planar, q, CFG), planar, CFG)
    with pytest.raises(ConfigError, match="grip_open"):
        parse_teleop_config({"grip_closed": 0.1, "grip_open": 0.05})
    (tmp_path / "t.yaml").write_text("max_stepp: 0.1\n")
    with pytest.raises(ConfigError, match="has no field 'max_stepp'; valid fields: .*max_step"):
        load_teleop_config(tmp_path / "t.yaml")


def test_engage_moves_to_first_sample_without_step_limit(planar):
    q = planar_traj(5)
    rec = recording_from_joints(planar, q, CFG)
    start = q[0].copy()
    start[[0, 4]] -= 1.0  # far from the first sample
    ep, stats = replay(rec, planar, CFG, instruction="x", initial_qpos=start)
    np.testing.assert_allclose(ep.action, q, atol=2e-3)
    assert stats.rejected_step == {"left": 0, "right": 0}
