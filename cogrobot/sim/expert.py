"""Waypoint experts: a task plans end-effector waypoints per arm; IK turns them into joint actions.

A plan is, per arm ("left"/"right"), a list of :class:`Waypoint` s. Between waypoints the
position follows a smooth (cosine) profile and the orientation a slerp; a waypoint's target may
be a function of the simulator state, evaluated when its segment starts. Every control step the
interpolated pose goes through :class:`~cogrobot.sim.mjik.SiteIK`, seeded with the previous
joint target, and the joint targets plus gripper openings are the recorded action.

A simulator that uses these experts provides ``layout`` (ActionLayout), ``arm_ik(arm)``
(a SiteIK for the arm's end-effector site), ``arm_qpos(arm)`` ((n,) current joints) and
``ee_pose(arm)`` (pos (3,), rot (3, 3)).
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cogrobot.core.simulator import Expert, Observation


@dataclass
class Waypoint:
    """Reach ``pos``/``rot`` in ``steps`` control steps, with the gripper opening ``grip`` in [0, 1].

    ``pos`` and ``rot`` may be callables ``f(sim) -> array``: they are evaluated when the segment
    starts, so a later segment can aim at where an object actually is by then (closed loop).
    ``pos = None`` holds the previous waypoint's target.
    """

    steps: int
    pos: np.ndarray | Callable | None
    rot: np.ndarray | Callable | None
    grip: float


def mat2quat(m: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (4,) unit quaternion (w, x, y, z)."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(m, dtype=np.float64).reshape(9))
    return q


def _quat2mat(q: np.ndarray) -> np.ndarray:
    import mujoco

    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, q / np.linalg.norm(q))
    return m.reshape(3, 3)


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Spherical interpolation of (4,) quaternions, taking the short way round."""
    dot = float(np.dot(q0, q1))
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - s) * theta) * q0 + np.sin(s * theta) * q1) / np.sin(theta)


class ArmTrack:
    """Steps one arm through its waypoints, resolving each segment's target when it starts."""

    def __init__(self, pos: np.ndarray, rot: np.ndarray, grip: float, waypoints: list[Waypoint]):
        self.pos, self.quat, self.grip = np.asarray(pos, float), mat2quat(rot), float(grip)
        self.waypoints = list(waypoints)
        self.length = sum(w.steps for w in self.waypoints)
        self._seg, self._k, self._target = -1, 0, None

    def next(self, sim) -> tuple[np.ndarray, np.ndarray, float]:
        """Pose (3,), rotation (3, 3) and gripper opening for the next control step (holds at the end)."""
        if self._seg < 0 or self._k >= self.waypoints[self._seg].steps:
            if self._target is not None:
                self.pos, self.quat = self._target
            if self._seg + 1 >= len(self.waypoints):
                return self.pos, _quat2mat(self.quat), self.grip
            self._seg, self._k = self._seg + 1, 0
            wp = self.waypoints[self._seg]
            if wp.pos is None:  # hold the previous target
                self._target = (self.pos, self.quat)
            else:
                pos = wp.pos(sim) if callable(wp.pos) else wp.pos
                rot = wp.rot(sim) if callable(wp.rot) else wp.rot
                self._target = (np.asarray(pos, float), mat2quat(np.asarray(rot, float)))
            self.grip = float(wp.grip)
        wp = self.waypoints[self._seg]
        self._k += 1
        s = 0.5 - 0.5 * np.cos(np.pi * self._k / wp.steps)
        pos = self.pos + s * (self._target[0] - self.pos)
        return pos, _quat2mat(slerp(self.quat, self._target[1], s)), self.grip


def yaw_rot(base: np.ndarray, yaw: float) -> np.ndarray:
    """Rotate the (3, 3) orientation ``base`` by ``yaw`` radians about the world z axis."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ base


class WaypointExpert(Expert):
    """Base of the scripted experts: subclasses implement :meth:`plan` for one task."""

    def __init__(self):
        self.sim = None
        self._tracks: dict[str, ArmTrack] = {}
        self._q: dict[str, np.ndarray] = {}
        self._t = 0
        self.ik_errors: list[float] = []

    @abstractmethod
    def plan(self, sim) -> dict[str, list[Waypoint]]:
        """Waypoints per arm for the state ``sim`` was just reset to."""

    def reset(self, sim) -> None:
        self.sim = sim
        self._t = 0
        self.ik_errors = []
        self._ik = {arm: sim.arm_ik(arm) for arm in ("left", "right")}
        self._q = {arm: sim.arm_qpos(arm) for arm in ("left", "right")}
        plans = self.plan(sim)
        self._tracks = {}
        for arm in ("left", "right"):
            pos, rot = sim.ee_pose(arm)
            self._tracks[arm] = ArmTrack(pos, rot, sim.grip_opening(arm), plans.get(arm, []))
        self.length = max(t.length for t in self._tracks.values())  # the shorter plan holds its last pose

    def act(self, obs: Observation) -> np.ndarray | None:
        if self._t >= self.length:
            return None
        parts = {}
        for arm in ("left", "right"):
            p, r, g = self._tracks[arm].next(self.sim)
            q, err = self._ik[arm].solve(self._q[arm], p, r)
            self.ik_errors.append(err)
            self._q[arm] = q
            parts[arm], parts[arm + "_grip"] = q, [g]
        self._t += 1
        return self.sim.layout.join(parts["left"], parts["left_grip"], parts["right"], parts["right_grip"])
