"""The ``aloha`` and ``panda-pair`` embodiments: the robots of the ``aloha`` and ``robosuite`` simulators.

Both give joint names and limits, the action layout, batched FK and IK through
:mod:`cogrobot.kinematics` (pytorch-kinematics) and clamp commands to limits. Poses are
end-effector poses (B, 4, 4) in the simulator's world frame, metres, of the same points the
scripted experts steer (so FK here matches the simulator's end-effector site).

- ``aloha``: 2 x 6-DoF ViperX 300s + grippers, the chains read from gym-aloha's shipped MJCF
  (``bimanual_viperx_transfer_cube.xml``) with a grip point 0.13 m out along each gripper link.
  Action (14,): left 6 joints, left gripper, right 6 joints, right gripper.
- ``panda-pair``: two Franka Pandas as robosuite places them ("opposed": robot 0 = left at
  y = -0.56 m facing +y, robot 1 = right at y = +0.56 m facing -y, bases 0.912 m up), chains from
  the Panda URDF robosuite ships, tool = robosuite's gripper grip site (0.2035 m past link 7,
  turned -135 deg about z). Action (16,): left 7 joints, left gripper, right 7, right gripper.
Grippers: 0 = closed, 1 = open.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from pydantic import Field

from cogrobot.core import ComponentConfig
from cogrobot.core.errors import require
from cogrobot.hookspecs import hookimpl
from cogrobot.kinematics import SIDES, ArmPair, IKConfig, KinematicChain, Placement, TwoArmEmbodiment, pose_from_xyz_rpy
from cogrobot.sim.aloha_scene import model_path


class AlohaEmbodiment(TwoArmEmbodiment):
    """ALOHA: two ViperX 300s 6-DoF arms with parallel grippers, kinematics from gym-aloha's MJCF."""

    name = "aloha"
    arm_joints = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")

    class Config(ComponentConfig):
        ik: IKConfig = Field(default_factory=IKConfig, description="Batched IK settings.")

    def __init__(self, config=None):
        super().__init__(config)
        require("mujoco", "embodiment 'aloha'", "sim")
        xml, assets = _aloha_mjcf(model_path("transfer-cube"))
        chains = {
            s: KinematicChain.from_mjcf(xml, f"cogrobot_{s}_ee", "", assets, self.config.ik.settings()) for s in SIDES
        }
        eye = np.eye(4, dtype=np.float32)
        self.arms = ArmPair(chains, {s: eye for s in SIDES}, {s: eye for s in SIDES})


def _aloha_mjcf(path: Path) -> tuple[str, dict[str, bytes]]:
    """MJCF text of the ALOHA scene with the grip-point sites, and its mesh files as assets."""
    import mujoco

    from cogrobot.sim.aloha_scene import EE_OFFSET

    spec = mujoco.MjSpec.from_file(str(path))
    spec.delete(spec.body("box"))  # pytorch-kinematics reads only the arms (it has no free joints)
    for side in SIDES:
        spec.body(f"vx300s_{side}/gripper_link").add_site(name=f"cogrobot_{side}_ee", pos=[EE_OFFSET, 0, 0])
    spec.compile()
    assets = {p.name: p.read_bytes() for p in path.parent.iterdir() if p.suffix.lower() == ".stl"}
    return spec.to_xml(), assets


PANDA_TOOL = pose_from_xyz_rpy((0.0, 0.0, 0.2035), (0.0, 0.0, math.atan2(-0.70676, -0.70746)))


class PandaPairEmbodiment(TwoArmEmbodiment):
    """Two Franka Panda arms (7 joints each) and grippers, placed as robosuite's two-arm tasks place them."""

    name = "panda-pair"
    arm_joints = tuple(f"joint{i}" for i in range(1, 8))

    class Config(ComponentConfig):
        left_base: Placement = Field(
            default_factory=lambda: Placement(xyz=(0.0, -0.56, 0.912), rpy=(0.0, 0.0, math.pi / 2)),
            description="Pose of the left (robosuite robot 0) Panda's base in the world frame.",
        )
        right_base: Placement = Field(
            default_factory=lambda: Placement(xyz=(0.0, 0.56, 0.912), rpy=(0.0, 0.0, -math.pi / 2)),
            description="Pose of the right (robosuite robot 1) Panda's base in the world frame.",
        )
        ik: IKConfig = Field(default_factory=IKConfig, description="Batched IK settings.")

    def __init__(self, config=None):
        super().__init__(config)
        robosuite = require("robosuite", "embodiment 'panda-pair'", "sim")
        urdf = Path(robosuite.__file__).parent / "models/assets/bullet_data/panda_description/urdf/panda_arm.urdf"
        text = urdf.read_text()
        chains = {
            s: KinematicChain.from_urdf(text, "panda_link7", "panda_link0", self.config.ik.settings()) for s in SIDES
        }
        c = self.config
        self.arms = ArmPair(
            chains, {"left": c.left_base.matrix(), "right": c.right_base.matrix()}, {s: PANDA_TOOL for s in SIDES}
        )


@hookimpl
def register_embodiments(register):
    register(AlohaEmbodiment)
    register(PandaPairEmbodiment)
