"""Teleoperation retargeting settings: frames T1/T2 per hand, gripper calibration and the step limit.

``T_arm = T1 . T_hand . T2``: T1 maps the tracking device's frame to the robot frame, T2 maps the
tracked wrist frame onto the arm's tool frame. Load from YAML with :func:`load_teleop_config`.
"""

from __future__ import annotations

import math
import os
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from cogrobot.core.component import describe_validation_error
from cogrobot.core.errors import ConfigError


class Transform(BaseModel):
    """A rigid transform as a translation and URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll))."""

    model_config = ConfigDict(extra="forbid")
    xyz: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="Translation, metres.")
    rpy: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="Roll, pitch, yaw, radians.")

    def matrix(self) -> np.ndarray:
        from cogrobot.kinematics import pose_from_xyz_rpy

        return pose_from_xyz_rpy(self.xyz, self.rpy).astype(np.float64)

    @classmethod
    def from_matrix(cls, m: np.ndarray) -> Transform:
        from cogrobot.kinematics import rpy_from_matrix

        return cls(xyz=tuple(float(v) for v in m[:3, 3]), rpy=rpy_from_matrix(m[:3, :3]))


#: OpenXR / WebXR tracking space (x right, y up, z towards the user) -> robot frame (x forward, y left, z up):
#: robot x = -device z, robot y = -device x, robot z = device y.
OPENXR_TO_ROBOT = Transform(rpy=(math.pi / 2, 0.0, -math.pi / 2))
#: OpenXR wrist joint (z from the fingers to the wrist, y out of the back of the hand) -> tool frame whose z
#: points along the fingers (the approach direction of a flange-mounted gripper): a half turn about x.
OPENXR_WRIST_TO_TOOL = Transform(rpy=(math.pi, 0.0, 0.0))


class HandMapping(BaseModel):
    """How one tracked hand drives one arm."""

    model_config = ConfigDict(extra="forbid")
    t1: Transform = Field(
        default_factory=lambda: OPENXR_TO_ROBOT.model_copy(), description="T1: device frame -> robot frame."
    )
    t2: Transform = Field(
        default_factory=lambda: OPENXR_WRIST_TO_TOOL.model_copy(),
        description="T2: tracked wrist frame -> arm tool frame.",
    )


class TeleopConfig(BaseModel):
    """Retargeting settings; every length in metres, every angle in radians."""

    model_config = ConfigDict(extra="forbid")
    left: HandMapping = Field(default_factory=HandMapping, description="The left hand drives the left arm.")
    right: HandMapping = Field(default_factory=HandMapping, description="The right hand drives the right arm.")
    grip_closed: float = Field(
        0.015, ge=0, description="Calibrated thumb-index distance (m) at which the gripper command is 0 (closed)."
    )
    grip_open: float = Field(
        0.09, gt=0, description="Calibrated thumb-index distance (m) at which the command is 1 (open)."
    )
    max_step: float = Field(
        0.1,
        gt=0,
        description="Largest change of any arm joint (rad) allowed between consecutive commands; a larger IK "
        "solution is not executed: the arm holds and the rejection is counted.",
    )
    ik_iterations: int = Field(
        20,
        ge=1,
        description="Most IK iterations per arm and sample after the first. These solves start from the current "
        "joints (the last good command: a warm start) with no random restarts, since only a solution within "
        "max_step of them is executed; a reachable target converges in a few (at most 11 in the tests), an "
        "unreachable one is given up after this many instead of about 60 from the seed plus about 40 for each "
        "of 10 random restarts. The first sample (engage) uses the embodiment's full IK.",
    )
    engage_steps: int = Field(
        30,
        ge=1,
        description="With a simulator: commands that move the arms from the simulator's initial joints to the "
        "first sample's IK solution before the recording is replayed (no step limit on the first sample).",
    )
    reference: Literal["command", "measured"] = Field(
        "command",
        description="The arm's 'current joints' that seed IK, that max_step is measured from and that a rejected "
        "arm holds: the last command, or the simulator's measured joints (these lag a PD-controlled arm, so "
        "controller lag then counts against max_step). Without a simulator both are the same.",
    )
    stride: int | None = Field(
        None,
        ge=1,
        description="Use every stride-th sample (60 Hz recording, stride 3 -> a 20 Hz episode). Default: with a "
        "simulator, the sample nearest each control tick (real-time speed); without one, every sample.",
    )

    @model_validator(mode="after")
    def _grip_order(self):
        if self.grip_open <= self.grip_closed:
            raise ValueError(f"grip_open ({self.grip_open}) must exceed grip_closed ({self.grip_closed})")
        return self

    def mapping(self, arm: str) -> HandMapping:
        return self.left if arm == "left" else self.right


def parse_teleop_config(params: dict | None, source: str = "teleop config") -> TeleopConfig:
    try:
        return TeleopConfig.model_validate(dict(params or {}))
    except ValidationError as exc:
        raise ConfigError(describe_validation_error(exc, source, TeleopConfig)) from None


def load_teleop_config(path: str | os.PathLike | None, sets: dict | None = None) -> TeleopConfig:
    """Read a YAML teleop config (``None``: the defaults) and apply top-level overrides ``sets``."""
    from cogrobot.config.files import read_yaml

    data = read_yaml(path, "teleop config") if path is not None else {}
    data.update(sets or {})
    return parse_teleop_config(data, f"teleop config {path}" if path else "teleop config")
