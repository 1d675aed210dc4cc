"""Simulator ``realman``: two Realman RM75 arms with parallel grippers at a table, the paper's real-world tasks.

Action (16,) = [left arm 7 joints, left gripper opening, right arm 7 joints, right gripper opening],
the ``realman`` embodiment's layout; the scene (``cogrobot.sim.realman_scene``) is built from the
embodiment's RM75 model, in its robot frame, so the embodiment's FK is the simulated flange pose.
Arm joint targets go to torque-limited PD position actuators; an opening g in [0, 1] becomes each
finger's target g * 4 cm (an opening of 0-8 cm between the pads). A control step is 0.02 s (10
physics steps of 2 ms, 50 Hz). The configured camera is rendered at ``image_size`` x ``image_size``,
without shadows or multisampling unless ``fast_render`` is off, and, with ``extra_cameras``, each of those
into ``Observation.views`` (same renderer and size).

Tasks (initial states drawn from ``seed``; the ranges are the ``*_RANGE`` constants):
- ``lift-bag``: a duffel bag (40 x 16 x 12 cm, 0.5 kg) with a handle bar on top near each end. Success:
  its bottom (the lowest corner of its body, so a bag tilted with one end on the table does not count) is
  more than ``LIFT_HEIGHT`` above the table and both fingers of each gripper touch it.
- ``pull-box``: a box (10 x 16 x 10 cm, 0.5 kg) and, between it and the robot, a 55 cm rope (12 capsules
  of 4 cm on ball joints, 18 mm thick, a 36 mm ball at each end). Success: the box has moved
  ``PULL_DISTANCE`` towards the robot (along -x) from where it settled after the reset, stands upright
  (``BOX_UPRIGHT``: tipped over its front edge, its centre moves 10 cm towards the robot unpulled) and the rope
  is doing the pulling: it touches the box's far face below its top (``rope_behind_box``), so a box pushed or
  dragged by the grippers alone, or with the rope lying on it, is no success.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from cogrobot.core import ActionLayout, Observation, Simulator
from cogrobot.hookspecs import hookimpl
from cogrobot.sim import realman_scene as scene
from cogrobot.sim.mujoco_arms import MujocoArms, MujocoArmsConfig

TASKS = {
    "lift-bag": "grasp the bag by its two handles with both arms and lift it",
    "pull-box": "place the rope behind the box with both arms and pull the box towards you",
}
PHYSICS_PER_STEP = 10
SETTLE_STEPS = 50  # physics steps after a reset so the objects rest before the first frame
#: start pose of each arm: gripper pointing down 0.3 m in front of its base, grip point 0.25 m above the table
START_ARM = np.array([0.0, 0.66, 0.0, 1.73, 0.0, 0.75, 0.0])
LIFT_HEIGHT = 0.08  # lift-bag: bag bottom above the table top, metres
PULL_DISTANCE = 0.08  # pull-box: box displacement towards the robot, metres
BOX_UPRIGHT = 0.9  # pull-box: least cosine between the box's z axis and the world's (tilted < 25 deg)
#: initial-state ranges (low, high): centre x, centre y, yaw (rad)
BAG_RANGE = ((0.28, -0.04, -0.26), (0.36, 0.04, 0.26))
BOX_RANGE = ((0.37, -0.03, -0.2), (0.40, 0.03, 0.2))
#: rope: distance in front of the box's front face, centre y, random bend per joint (rad)
ROPE_RANGE = ((0.08, -0.02), (0.11, 0.02))
ROPE_BEND = 0.04


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


class RealmanSim(MujocoArms, Simulator):
    """Two RM75 arms + grippers: ``lift-bag`` and ``pull-box`` (the paper's real-world tasks)."""

    name = "realman"
    tasks = TASKS
    has_geometry = True
    test_params = {"task": "lift-bag", "image_size": 32, "horizon": 50}
    physics_per_step = PHYSICS_PER_STEP

    class Config(MujocoArmsConfig):
        task: Literal["lift-bag", "pull-box"] = Field("lift-bag", description="Bimanual task.")
        camera: str = Field(
            "front",
            description="Camera for the observation image: front (across the table, facing the robot; the left "
            "arm is on the image's right), top (straight down), behind (over the robot's shoulders), left_wrist "
            "or right_wrist (on a gripper, looking out between its fingers).",
        )

    def __init__(self, config=None):
        super().__init__(config)
        mujoco = self._start_mujoco()
        cfg = self.config
        self.model = m = scene.load_model(cfg.task, cfg.fast_render)
        self.data = mujoco.MjData(m)
        self._check_cameras()
        self.layout = ActionLayout(left_arm=7, right_arm=7)
        self._qadr, self._fingers, self._act, self._finger_act = {}, {}, {}, {}
        for side in scene.SIDES:
            self._qadr[side] = np.array([m.jnt_qposadr[m.joint(n).id] for n in self.joint_names(side)])
            self._fingers[side] = [m.jnt_qposadr[m.joint(f"{side}/finger{k}").id] for k in (0, 1)]
            self._act[side] = [m.actuator(n).id for n in self.joint_names(side)]
            self._finger_act[side] = m.actuator(f"{side}/gripper").id
        self._finger_geoms = {s: {m.geom(f"{s}/finger{k}").id for k in (0, 1)} for s in scene.SIDES}
        obj = "bag" if cfg.task == "lift-bag" else "box"
        self._object_body = m.body(obj).id
        self._object_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] == self._object_body}
        self._free = m.jnt_qposadr[m.joint(obj).id]
        self._rope_geoms = {g for g in range(m.ngeom) if m.body(int(m.geom_bodyid[g])).name.startswith("rope/")}
        self._renderer = self._open_renderer()
        self.failure: str | None = None
        self._steps = 0
        self._start_x = 0.0

    # -- Simulator ---------------------------------------------------------------------------
    @property
    def instruction(self) -> str:
        return TASKS[self.config.task]

    @property
    def embodiment(self) -> str:
        return "realman"

    def reset(self, seed: int) -> Observation:
        mj, m, d = self._mj, self.model, self.data
        mj.mj_resetData(m, d)
        rng = np.random.default_rng(seed)
        for side in scene.SIDES:
            d.qpos[self._qadr[side]] = START_ARM
            d.qpos[self._fingers[side]] = scene.FINGER_STROKE
        if self.config.task == "lift-bag":
            x, y, yaw = rng.uniform(*BAG_RANGE)
            d.qpos[self._free : self._free + 7] = [x, y, scene.TABLE_TOP + scene.BAG[2], *_yaw_quat(yaw)]
        else:
            x, y, yaw = rng.uniform(*BOX_RANGE)
            d.qpos[self._free : self._free + 7] = [x, y, scene.TABLE_TOP + scene.BOX[2], *_yaw_quat(yaw)]
            gap, y0 = rng.uniform(*ROPE_RANGE)
            rope = m.jnt_qposadr[m.joint("rope").id]
            half = scene.ROPE_LENGTH / 2 - scene.KNOB
            d.qpos[rope : rope + 7] = [x - scene.BOX[0] - gap, y0 + half, scene.TABLE_TOP + scene.KNOB, 1, 0, 0, 0]
            for k in range(scene.ROPE_SEGMENTS):  # a gently bent rope: a small turn about z at each joint
                adr = m.jnt_qposadr[m.joint(f"rope/seg{k}").id]
                d.qpos[adr : adr + 4] = _yaw_quat(rng.uniform(-ROPE_BEND, ROPE_BEND))
        d.ctrl[:] = 0
        self._settle(self.layout.join(START_ARM, [1.0], START_ARM, [1.0]), SETTLE_STEPS)
        self._start_x = float(d.xpos[self._object_body][0])
        return self._observation()

    def success(self) -> bool:
        if self.failure is not None:
            return False
        pos, rot = self.data.xpos[self._object_body], self.data.xmat[self._object_body].reshape(3, 3)
        if self.config.task == "lift-bag":
            bottom = float(pos[2] - np.abs(rot[2]) @ scene.BAG) - scene.TABLE_TOP  # the body's lowest corner
            return bottom > LIFT_HEIGHT and all(self.holding(side) for side in scene.SIDES)
        pulled = self._start_x - float(pos[0]) > PULL_DISTANCE and float(rot[2, 2]) > BOX_UPRIGHT
        return pulled and self.rope_behind_box()

    def expert(self):
        from cogrobot.sim.realman_experts import EXPERTS

        return EXPERTS[self.config.task]()

    # -- state the experts, tests and embodiment checks use ------------------------------------
    def holding(self, side: str) -> bool:
        """Both fingers of ``side``'s gripper touch the task's object (the bag or the box)."""
        touched = set()
        con = self.data.contact[: self.data.ncon]
        for a, b in zip(con.geom1, con.geom2):
            for f, o in ((a, b), (b, a)):
                if f in self._finger_geoms[side] and o in self._object_geoms:
                    touched.add(int(f))
        return touched == self._finger_geoms[side]

    def rope_behind_box(self) -> bool:
        """pull-box: a rope geom touches the box's far face (the side away from the robot: box frame x within a
        rope's thickness of +half size) below its top: the rope lies behind the box, where pulling it moves the
        box. A rope lying on the box's top or along a side face is not behind it."""
        pos, rot = self.data.xpos[self._object_body], self.data.xmat[self._object_body].reshape(3, 3)
        far, top = scene.BOX[0] - 2 * scene.ROPE_RADIUS, scene.BOX[2] - scene.ROPE_RADIUS
        for con in self.data.contact[: self.data.ncon]:
            pair = {int(con.geom1), int(con.geom2)}
            if pair & self._rope_geoms and pair & self._object_geoms:
                x, _, z = rot.T @ (con.pos - pos)  # the contact point in the box's frame
                if x > far and z < top:
                    return True
        return False

    def _command(self, action: np.ndarray) -> None:
        parts = self.layout.split(action)
        for side in scene.SIDES:
            self.data.ctrl[self._act[side]] = parts[f"{side}_arm"]  # actuators clip to the joint ranges
            g = float(np.clip(parts[f"{side}_gripper"][0], 0.0, 1.0))
            self.data.ctrl[self._finger_act[side]] = g * scene.FINGER_STROKE

    def joint_names(self, side: str) -> list[str]:
        return [f"{side}/joint{i}" for i in range(1, 8)]

    def grip_opening(self, side: str) -> float:
        pos = float(np.mean(self.data.qpos[self._fingers[side]]))
        return float(np.clip(pos / scene.FINGER_STROKE, 0.0, 1.0))


@hookimpl
def register_simulators(register):
    register(RealmanSim)
