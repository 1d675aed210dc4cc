"""The ``realman`` embodiment: two 7-DoF Realman RM75 arms with one gripper each (the paper's platform).

The arm model is generated from Realman's published modified-DH table (see docs/embodiments.md for the
source and what could not be verified) into ``cogrobot/assets/realman/rm75_<variant>.urdf``; regenerate
with ``python -m cogrobot.plugins.embodiment_realman``. Action layout: left arm 7, left gripper 1, right
arm 7, right gripper 1 (16 values). Joint positions in radians; grippers 0 = closed, 1 = open.
Poses are tool-centre-point poses (B, 4, 4) in the robot frame, metres; where each arm's base sits in
that frame is configuration (``left_base`` / ``right_base``).
"""

from __future__ import annotations

import math
from importlib import resources
from typing import Literal

from pydantic import Field

from cogrobot.core import ComponentConfig
from cogrobot.core.errors import ConfigError
from cogrobot.hookspecs import hookimpl
from cogrobot.kinematics import (
    SIDES,
    ArmPair,
    IKSettings,
    KinematicChain,
    MDHJoint,
    Placement,
    TwoArmEmbodiment,
    mdh_to_urdf,
    pose_from_xyz_rpy,
)

#: Realman "RM75系列参数及D-H模型" (develop.realman-robotics.com/robot/robotParameter/RM75OntologyParameters):
#: (a_{i-1} mm, alpha_{i-1} deg, d_i mm, offset deg), joint range deg (symmetric), max speed deg/s.
RM75_MDH = (
    (0.0, 0.0, 240.5, 0.0, 178.0, 180.0),
    (0.0, -90.0, 0.0, 0.0, 130.0, 180.0),
    (0.0, 90.0, 256.0, 0.0, 178.0, 225.0),
    (0.0, -90.0, 0.0, 0.0, 135.0, 225.0),
    (0.0, 90.0, 210.0, 0.0, 178.0, 225.0),
    (0.0, -90.0, 0.0, 0.0, 128.0, 225.0),
    (0.0, 90.0, None, 0.0, 360.0, 225.0),  # d7 depends on the variant
)
#: Flange distance d7 in mm per variant (same page): standard arm and the six-axis force-sensor arm.
RM75_D7 = {"b": 144.0, "6f": 172.5}
ARM_DOF = 7


def rm75_joints(variant: str) -> list[MDHJoint]:
    """The seven MDH joints of one RM75 arm, in metres and radians."""
    out = []
    for a, alpha, d, off, rng, vel in RM75_MDH:
        d = RM75_D7[variant] if d is None else d
        lim = math.radians(rng)
        out.append(MDHJoint(a / 1000, math.radians(alpha), d / 1000, math.radians(off), -lim, lim, math.radians(vel)))
    return out


def rm75_urdf_text(variant: str) -> str:
    return mdh_to_urdf(f"rm75_{variant}", rm75_joints(variant))


def urdf_path(variant: str):
    return resources.files("cogrobot") / "assets" / "realman" / f"rm75_{variant}.urdf"


class RealmanEmbodiment(TwoArmEmbodiment):
    """Two Realman RM75 arms (7 joints each) and two grippers, kinematics from the published MDH table."""

    name = "realman"
    arm_joints = tuple(f"joint{i}" for i in range(1, ARM_DOF + 1))

    class Config(ComponentConfig):
        variant: Literal["b", "6f"] = Field(
            "b",
            description="RM75 variant: 'b' (standard, flange d7 = 144 mm) or '6f' (six-axis force sensor, 172.5 mm).",
        )
        left_base: Placement = Field(
            default_factory=lambda: Placement(xyz=(0.0, 0.3, 0.0)),
            description="Where the left arm's base sits in the robot frame (default: 0.3 m to the left, upright).",
        )
        right_base: Placement = Field(
            default_factory=lambda: Placement(xyz=(0.0, -0.3, 0.0)),
            description="Where the right arm's base sits in the robot frame (default: 0.3 m to the right, upright).",
        )
        tool_offset: float = Field(
            0.0, ge=0.0, description="Flange -> tool-centre-point distance along the flange z axis, metres."
        )
        pos_tolerance: float = Field(1e-3, gt=0, description="IK position tolerance, metres.")
        rot_tolerance: float = Field(1e-2, gt=0, description="IK rotation tolerance, radians.")
        ik_retries: int = Field(10, ge=1, description="IK attempts per target: the seed plus random configurations.")
        ik_iterations: int = Field(60, ge=1, description="Maximum damped-least-squares iterations per IK solve.")

    def __init__(self, config=None):
        super().__init__(config)
        path = urdf_path(self.config.variant)
        if not path.is_file():
            raise ConfigError(
                f"embodiment 'realman': missing model file {path}; regenerate it (see docs/embodiments.md)"
            )
        text = path.read_text()
        c = self.config
        settings = IKSettings(c.pos_tolerance, c.rot_tolerance, c.ik_retries, c.ik_iterations)
        tool = pose_from_xyz_rpy((0.0, 0.0, c.tool_offset), (0.0, 0.0, 0.0))
        chains = {arm: KinematicChain.from_urdf(text, f"link{ARM_DOF}", "base_link", settings) for arm in SIDES}
        self.arms = ArmPair(
            chains, {"left": c.left_base.matrix(), "right": c.right_base.matrix()}, {"left": tool, "right": tool}
        )


@hookimpl
def register_embodiments(register):
    register(RealmanEmbodiment)


def write_urdfs() -> list[str]:
    """(Re)generate the RM75 URDF files from :data:`RM75_MDH`; returns the paths written."""
    from cogrobot.io import write_text

    written = []
    for variant in RM75_D7:
        path = str(urdf_path(variant))
        write_text(path, rm75_urdf_text(variant))
        written.append(path)
    return written


if __name__ == "__main__":
    print("\n".join(write_urdfs()))
