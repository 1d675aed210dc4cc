"""Scripted experts for the robosuite bimanual tasks, planned as end-effector waypoints.

Each expert reads the object poses after reset, plans top-down (or side) grasps per arm as
:class:`~cogrobot.sim.expert.Waypoint` s, and leaves IK to :class:`~cogrobot.sim.expert.WaypointExpert`.
Gripper orientations are "pointing down" frames yawed about world z; a yaw is always taken
modulo pi so the wrist turns the short way. The handover and transport experts share one
hammer hand-over (:class:`HammerHandover`); later segments aim at where objects are by then.
"""

from __future__ import annotations

import numpy as np

from cogrobot.sim.expert import Waypoint, WaypointExpert, yaw_rot


def down_frame(rot: np.ndarray) -> np.ndarray:
    """The pointing-down (z = -world z) frame closest to ``rot``, keeping its horizontal y axis."""
    y = rot[:, 1].copy()
    y[2] = 0.0
    y /= np.linalg.norm(y)
    z = np.array([0.0, 0.0, -1.0])
    return np.stack([np.cross(y, z), y, z], axis=1)


def wrap_half_pi(a: float) -> float:
    """Angle modulo pi, in [-pi/2, pi/2): grippers are symmetric under a half turn."""
    return float((a + np.pi / 2) % np.pi - np.pi / 2)


def yaw_of(rot: np.ndarray, axis: int = 1) -> float:
    """World-z yaw of one column of a (3, 3) rotation."""
    v = rot[:, axis]
    return float(np.arctan2(v[1], v[0]))


def grasp_frame(sim, arm: str, closing_dir: np.ndarray) -> np.ndarray:
    """Down-pointing gripper frame whose fingers close along the horizontal ``closing_dir``.

    robosuite's grippers close along the grip site's x axis.
    """
    base = down_frame(sim.ee_pose(arm)[1])
    delta = wrap_half_pi(np.arctan2(closing_dir[1], closing_dir[0]) - yaw_of(base, axis=0))
    return yaw_rot(base, delta)


def _site(sim, name: str) -> tuple[np.ndarray, np.ndarray]:
    sid = sim.model.site(name).id
    return sim.data.site_xpos[sid].copy(), sim.data.site_xmat[sid].reshape(3, 3).copy()


class TwoArmLiftExpert(WaypointExpert):
    """Each arm grasps the nearer pot handle from above, both close, then lift together."""

    lift = 0.22

    def plan(self, sim):
        h0, pot_rot = _site(sim, "pot_handle0")
        h1, _ = _site(sim, "pot_handle1")
        left_pos = sim.ee_pose("left")[0]
        handles = (h0, h1) if np.linalg.norm(h0 - left_pos) < np.linalg.norm(h1 - left_pos) else (h1, h0)
        closing = pot_rot[:, 1]  # the handle bar runs along the pot's x; close across it
        plans = {}
        for arm, h in zip(("left", "right"), handles):
            rot = grasp_frame(sim, arm, closing)
            grasp = h + np.array([0.0, 0.0, -0.005])
            plans[arm] = [
                Waypoint(40, h + [0, 0, 0.12], rot, 1.0),
                Waypoint(25, grasp, rot, 1.0),
                Waypoint(15, grasp, rot, 0.0),
                Waypoint(60, grasp + [0, 0, self.lift], rot, 0.0),
                Waypoint(15, grasp + [0, 0, self.lift], rot, 0.0),
            ]
        return plans


def _body(sim, name: str) -> tuple[np.ndarray, np.ndarray]:
    bid = sim.model.body(name).id
    return sim.data.xpos[bid].copy(), sim.data.xmat[bid].reshape(3, 3).copy()


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest (3, 3) rotation taking unit vector ``a`` to unit vector ``b``."""
    v, c = np.cross(a, b), float(np.dot(a, b))
    if c < -0.999999:  # opposite: half a turn about any axis normal to a
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


class TwoArmPegInHoleExpert(WaypointExpert):
    """The hole arm turns the plate to face the peg arm; the peg arm lines the peg up and pushes it through.

    robosuite welds the peg and the hole to the two hands, so targets for the objects become
    grip-site targets through the (constant) grip-site -> object transforms, measured when each
    segment starts.
    """

    meet = np.array([0.0, 0.08, 1.0])  # where the hole's centre is brought
    approach = 0.25  # peg centre this far before the hole's centre, then pushed to it (m)

    def plan(self, sim):
        peg_pos, _ = _body(sim, "peg_main")
        dist = {arm: np.linalg.norm(sim.ee_pose(arm)[0] - peg_pos) for arm in ("left", "right")}
        peg_arm = min(dist, key=dist.get)
        hole_arm = "right" if peg_arm == "left" else "left"

        def centre_of(hole_pos, hole_rot):
            return hole_pos + hole_rot @ np.array([0.1, 0, 0])  # robosuite's hole centre

        # hole arm: turn the plate a quarter about the vertical so its normal points along y, centre to `meet`
        ee_pos, ee_rot = sim.ee_pose(hole_arm)
        hole_pos, hole_rot = _body(sim, "hole_main")
        rel_c = ee_rot.T @ (centre_of(hole_pos, hole_rot) - ee_pos)
        normal = hole_rot[:, 2]
        side = sim.ee_pose(peg_arm)[0] - self.meet
        turn = yaw_rot(np.eye(3), np.pi / 2)
        if abs(np.dot(turn @ normal, side / np.linalg.norm(side))) < abs(
            np.dot(turn.T @ normal, side)
        ) / np.linalg.norm(side):
            turn = turn.T
        hole_ee_rot = turn @ ee_rot
        hole_ee_pos = self.meet - hole_ee_rot @ rel_c

        def peg_target(along: float, part: str):
            """Grip-site target putting the peg's centre ``along`` m before the hole's centre, on its axis."""

            def f(sim):
                hole_pos, hole_rot = _body(sim, "hole_main")
                p_pos, p_rot = _body(sim, "peg_main")
                ee_pos, ee_rot = sim.ee_pose(peg_arm)
                centre = centre_of(hole_pos, hole_rot)
                axis = hole_rot[:, 2] * (np.sign(np.dot(hole_rot[:, 2], centre - p_pos)) or 1.0)  # into the hole
                want_rot = _rotation_between(p_rot[:, 2], axis) @ p_rot
                rel_rot, rel_pos = ee_rot.T @ p_rot, ee_rot.T @ (p_pos - ee_pos)  # peg in the grip-site frame
                ee_want_rot = want_rot @ rel_rot.T
                return ee_want_rot if part == "rot" else centre - axis * along - ee_want_rot @ rel_pos

            return f

        return {
            hole_arm: [Waypoint(60, hole_ee_pos, hole_ee_rot, 0.0), Waypoint(120, hole_ee_pos, hole_ee_rot, 0.0)],
            peg_arm: [
                Waypoint(60, peg_target(self.approach, "pos"), peg_target(self.approach, "rot"), 0.0),
                Waypoint(20, peg_target(self.approach, "pos"), peg_target(self.approach, "rot"), 0.0),
                Waypoint(60, peg_target(0.0, "pos"), peg_target(0.0, "rot"), 0.0),
                Waypoint(40, None, None, 0.0),  # hold where the push ended (the peg is in the hole now)
            ],
        }


def _geom(sim, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position (3,), rotation (3, 3) and size (3,) of a geom."""
    gid = sim.model.geom(name).id
    return sim.data.geom_xpos[gid].copy(), sim.data.geom_xmat[gid].reshape(3, 3).copy(), sim.model.geom_size[gid].copy()


class HammerHandover:
    """The hand-over of a robosuite hammer lying on its side, shared by the handover and transport experts.

    The left arm takes the handle from above near the head, turns the hammer about the vertical so
    the handle runs along world x (the nearer way, at most a quarter turn) and brings the handle's
    centre to ``meet``; the right arm takes the handle's free end with its gripper leaning ``tilt``
    outwards from pointing down (so the two hands keep apart), aiming at where the handle is when
    its approach starts. The handle's box faces stay horizontal and vertical throughout, and both
    grippers close across the flat vertical faces. Planned from the hammer's pose at plan time.
    """

    def __init__(self, sim, handle: str, meet, head_gap: float = 0.025, end_gap: float = 0.03, tilt=np.pi / 4):
        self.handle, self.end_gap = handle, end_gap
        c, rot, size = _geom(sim, handle)
        axis = rot[:, 2].copy()  # handle axis, pointing at the head
        axis[2] = 0.0
        axis /= np.linalg.norm(axis)
        self.grasp = c + axis * (size[2] - head_gap)
        self.grasp_rot = grasp_frame(sim, "left", np.cross([0.0, 0.0, 1.0], axis))
        head_x = 1.0 if axis[0] >= 0 else -1.0
        turn = yaw_rot(np.eye(3), np.arctan2(0.0, head_x) - np.arctan2(axis[1], axis[0]))  # within +-pi/2
        self.meet = np.asarray(meet, float)
        self.meet_pos, self.meet_rot = self.meet + turn @ (self.grasp - c), turn @ self.grasp_rot
        free = np.array([-head_x, 0.0, 0.0])  # where the handle's free end points at the hand-over
        self.approach = np.cos(tilt) * np.array([0.0, 0.0, -1.0]) - np.sin(tilt) * free
        base = grasp_frame(sim, "right", np.array([0.0, 1.0, 0.0]))
        self.take_rot = _rotation_between(base[:, 2], self.approach) @ base
        self.take_planned = self.meet + free * (size[2] - end_gap)

    def take(self, back: float):
        """Right grip-site target ``back`` m before the handle's free-end grasp point, from its pose then."""

        def f(sim):
            c, rot, size = _geom(sim, self.handle)
            return c - rot[:, 2] * (size[2] - self.end_gap) - self.approach * back

        return f


class TwoArmHandoverExpert(WaypointExpert):
    """The left arm picks the hammer off the table and holds it up level; the right arm takes the
    handle's free end; the left lets go and moves up, out of the way."""

    meet = np.array([0.0, 0.05, 1.08])  # handle centre at the hand-over (>= 0.99 keeps the hammer "up")

    def plan(self, sim):
        h = HammerHandover(sim, "hammer_handle", self.meet)
        grasp, rot = h.grasp + [0.0, 0.0, 0.002], h.grasp_rot
        return {
            "left": [
                Waypoint(40, grasp + [0, 0, 0.12], rot, 1.0),
                Waypoint(25, grasp, rot, 1.0),
                Waypoint(15, grasp, rot, 0.0),
                Waypoint(40, grasp + [0, 0, 0.15], rot, 0.0),
                Waypoint(60, h.meet_pos, h.meet_rot, 0.0),
                Waypoint(70, None, None, 0.0),  # while the right arm comes in and closes
                Waypoint(15, None, None, 1.0),
                Waypoint(30, lambda s: s.ee_pose("left")[0] + [0, 0, 0.1], h.meet_rot, 1.0),  # straight up, clear
            ],
            "right": [
                Waypoint(110, None, None, 1.0),
                Waypoint(70, h.take_planned - h.approach * 0.12, h.take_rot, 1.0),
                Waypoint(10, h.take(0.12), h.take_rot, 1.0),
                Waypoint(40, h.take(0.0), h.take_rot, 1.0),
                Waypoint(15, None, None, 0.0),
                Waypoint(70, None, None, 0.0),
            ],
        }


def box_grasp_frame(sim, arm: str, box_rot: np.ndarray) -> np.ndarray:
    """Down-pointing frame closing across the pair of a box's vertical faces nearer the gripper's current yaw."""
    cur = yaw_of(sim.ee_pose(arm)[1], axis=0)
    d = (yaw_of(box_rot, axis=0) - cur + np.pi / 4) % (np.pi / 2) - np.pi / 4
    return grasp_frame(sim, arm, np.array([np.cos(cur + d), np.sin(cur + d), 0.0]))


def _steps(waypoints: list[Waypoint]) -> int:
    return sum(w.steps for w in waypoints)


class TwoArmTransportExpert(WaypointExpert):
    """Left: lid off the start bin, then the hammer out of it and up to the hand-over; right: the trash
    into the trash bin, then the hammer from the left and into the target bin.

    The right arm carries the hammer over the target bin turned along one of the bin's diagonals
    (the hammer is nearly as long as the bin is wide), the one its IK reaches from where it is,
    then lowers it and lets go.
    """

    meet = np.array([0.0, 0.05, 1.08])  # handle centre at the hand-over
    lid_aside = np.array([-0.37, 0.0, 0.04])  # the lid is carried this far (off the bin, over the table) and dropped
    carry_z = 0.25  # hammer centre above the target bin's base while carried over its walls
    drop_z = 0.12  # and when let go

    def plan(self, sim):
        tg = sim.env.transport
        lid = _geom(sim, "transport_start_bin_lid_handle")[0] + [0.0, 0.0, 0.004]
        lid_rot = grasp_frame(sim, "left", np.array([1.0, 0.0, 0.0]))  # the handle bar runs along y
        h = HammerHandover(sim, "payload_handle", self.meet)
        hg, hrot = h.grasp + [0.0, 0.0, 0.002], h.grasp_rot
        trash, trash_rot, _ = _geom(sim, "trash_g0")
        trash, trash_grip = trash + [0.0, 0.0, 0.004], box_grasp_frame(sim, "right", trash_rot)
        chosen = {}  # the right arm's pose over the target bin, picked when that segment starts

        def bin_pose(sim):
            """Right grip-site pose over the target bin, picked once, when the carry starts."""
            if "pose" not in chosen:
                ee_pos, ee_rot = sim.ee_pose("right")
                c, rot, _ = _geom(sim, "payload_handle")
                centre = c + rot[:, 2] * _geom(sim, "payload_head")[2][2]  # middle of the hammer's length
                yaw = np.arctan2(rot[1, 2], rot[0, 2])
                dest = tg.target_bin_pos + [0.0, 0.0, self.carry_z]
                ik, q0 = sim.arm_ik("right"), sim.arm_qpos("right")
                best = None
                for k in range(4):  # the two diagonals within a quarter turn of the handle
                    d = (np.pi / 4 + k * np.pi / 2 - yaw + np.pi) % (2 * np.pi) - np.pi
                    if abs(d) <= np.pi / 2:
                        turn = yaw_rot(np.eye(3), d)
                        pose = (dest + turn @ (ee_pos - centre), turn @ ee_rot)
                        err = ik.solve(q0, *pose, iters=200)[1]
                        if best is None or err < best[0] - 1e-3:
                            best = (err, pose)
                chosen["pose"] = best[1]
            return chosen["pose"]

        def over_bin(sim):
            return bin_pose(sim)[0]

        def lowered(sim):
            return bin_pose(sim)[0] - [0.0, 0.0, self.carry_z - self.drop_z]

        def bin_rot(sim):
            return bin_pose(sim)[1]

        left = [
            Waypoint(30, lid + [0, 0, 0.1], lid_rot, 1.0),
            Waypoint(20, lid, lid_rot, 1.0),
            Waypoint(10, lid, lid_rot, 0.0),
            Waypoint(15, lid + [0, 0, 0.08], lid_rot, 0.0),
            Waypoint(35, lid + self.lid_aside, lid_rot, 0.0),
            Waypoint(8, None, None, 1.0),
            Waypoint(30, hg + [0, 0, 0.15], hrot, 1.0),
            Waypoint(25, hg, hrot, 1.0),
            Waypoint(10, hg, hrot, 0.0),
            Waypoint(25, hg + [0, 0, 0.2], hrot, 0.0),  # clear of the bin's walls
            Waypoint(45, h.meet_pos, h.meet_rot, 0.0),
        ]
        right = [
            Waypoint(30, trash + [0, 0, 0.1], trash_grip, 1.0),
            Waypoint(20, trash, trash_grip, 1.0),
            Waypoint(10, trash, trash_grip, 0.0),
            Waypoint(25, trash + [0, 0, 0.2], trash_grip, 0.0),
            Waypoint(30, tg.trash_bin_pos + [0, 0, 0.2], trash_grip, 0.0),
            Waypoint(8, None, None, 1.0),
        ]
        pre = 40  # the right arm arrives before the hand-over point as the left arm gets there
        right.append(Waypoint(max(1, _steps(left) - pre - _steps(right)), None, None, 1.0))
        right += [
            Waypoint(pre, h.take_planned - h.approach * 0.1, h.take_rot, 1.0),
            Waypoint(5, h.take(0.1), h.take_rot, 1.0),
            Waypoint(30, h.take(0.0), h.take_rot, 1.0),
            Waypoint(12, None, None, 0.0),
        ]
        left += [
            Waypoint(_steps(right) - _steps(left), None, None, 0.0),  # until the right arm has closed
            Waypoint(10, None, None, 1.0),
            Waypoint(20, lambda s: s.ee_pose("left")[0] + [0, 0, 0.1], h.meet_rot, 1.0),
        ]
        right += [
            Waypoint(14, None, None, 0.0),  # while the left arm lets go
            Waypoint(40, over_bin, bin_rot, 0.0),
            Waypoint(15, lowered, bin_rot, 0.0),
            Waypoint(8, None, None, 1.0),
            Waypoint(6, None, None, 1.0),
        ]
        return {"left": left, "right": right}


EXPERTS = {
    "two-arm-lift": TwoArmLiftExpert,
    "two-arm-handover": TwoArmHandoverExpert,
    "two-arm-transport": TwoArmTransportExpert,
    "two-arm-peg-in-hole": TwoArmPegInHoleExpert,
}
