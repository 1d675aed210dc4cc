"""The Realman dual-arm scene in MuJoCo: two RM75 arms with parallel grippers on a table, and the tasks' objects.

Shared by the ``realman`` simulator and its experts. The arms are built from the committed RM75 model
(``cogrobot/assets/realman/rm75_b.urdf``, the file the ``realman`` embodiment loads), so joint frames,
axes and limits are the embodiment's: the site ``cogrobot_<side>_flange`` is the embodiment's tool pose
(``tool_offset: 0``) and ``cogrobot_<side>_ee``, the grip point between the finger pads, its tool pose
with ``tool_offset: GRIP_OFFSET`` (both tested). The world frame is the embodiment's default robot
frame: bases upright at y = +0.3 (left) and -0.3 (right), z = 0, each on a pedestal 0.2 m above the
table top (``TABLE_TOP``), x pointing away from the robot over the table.

Link geometry is ours (the published page gives kinematics only): each segment between two joint
origins is a capsule, split half-way between the two links it joins, with a housing (a short
cylinder along the joint axis) at every joint. Masses are assumed (:data:`LINK_MASS`, 6.4 kg an arm
without its gripper), spread over a link's geoms by volume; inertias are MuJoCo's, computed from
those geoms. Links and fingers are gravity compensated (the real arm's controller does that) and
driven by torque-limited joint-position actuators (PD).

Gripper frame (``cogrobot_<side>_ee``: the flange frame moved along its z): z points out of the
gripper, the fingers slide along y, x = y cross z.

Collision groups (contype / conaffinity bits): table, objects, palms and fingers 1/1; arm links 2/1
(they touch the table, objects and the grippers, their own arm's too but for link 7, which carries it; not
each other); rope segments 4/1 (the table, the box and the grippers, not themselves nor the arm links).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from importlib import resources

import numpy as np

from cogrobot.core.errors import ConfigError, choices
from cogrobot.sim.cameras import look_at
from cogrobot.sim.expert import mat2quat

BASE_Y = {"left": 0.3, "right": -0.3}  # the realman embodiment's default placement, metres
SIDES = ("left", "right")
#: assumed link masses (kg) of link1..link7: 6.4 kg an arm (the gripper adds GRIPPER_MASS)
LINK_MASS = (1.3, 1.3, 1.0, 0.9, 0.8, 0.6, 0.5)
LINK_RADIUS = (0.045, 0.045, 0.04, 0.04, 0.035, 0.035, 0.032)
#: joint-position actuators: stiffness (N m / rad), damping (N m s / rad), torque limit (N m); joint armature
KP = (900.0, 900.0, 500.0, 500.0, 200.0, 200.0, 100.0)
KV = (30.0, 30.0, 15.0, 15.0, 5.0, 5.0, 2.0)
TORQUE = (80.0, 80.0, 40.0, 40.0, 15.0, 15.0, 10.0)
ARMATURE = (0.1, 0.1, 0.05, 0.05, 0.02, 0.02, 0.02)
#: Realman's maximum joint speeds (rad/s: 180 deg/s for joints 1-2, 225 for 3-7); passive joint damping
#: TORQUE / MAX_SPEED makes a torque-saturated joint settle near that speed (the actuator's own damping is
#: clipped with its force, so it cannot)
MAX_SPEED = (3.14, 3.14, 3.93, 3.93, 3.93, 3.93, 3.93)

# -- gripper (a generic parallel gripper: the paper does not name its gripper) ----------------------
PALM = (0.03, 0.045, 0.02)  # half sizes: x, y (the fingers' travel), z (out of the flange)
FINGER = (0.012, 0.006, 0.035)  # half sizes of a finger pad
FINGER_STROKE = 0.04  # each finger travels 0 .. 4 cm: an opening of 0 .. 8 cm between the pads
FINGER_KP, FINGER_KV, FINGER_FORCE = 1500.0, 30.0, 30.0
PALM_MASS, FINGER_MASS = 0.4, 0.1
#: contacts of the pads, the table, the pedestals and the objects: stiffer than MuJoCo's default (time constant
#: 0.02 s, impedance 0.9-0.95), 0.004 s being the stiffest a 2 ms step allows. With the default a light body
#: pressed by an arm sinks deep into what it lies on (a 10 g rope segment pushed with 70 N: ~15 cm in the
#: static limit; seen: 2-3 cm into the table); with these, about a millimetre
CONTACT_SOLREF, CONTACT_SOLIMP = [0.004, 1.0], [0.95, 0.99, 0.001, 0.5, 2.0]
STIFF = {"solref": CONTACT_SOLREF, "solimp": CONTACT_SOLIMP}
GRIPPER_MASS = PALM_MASS + 2 * FINGER_MASS
TIP_OFFSET = 2 * PALM[2] + 2 * FINGER[2]  # flange -> finger tips, 0.11 m
GRIP_OFFSET = TIP_OFFSET - 0.015  # flange -> grip point (1.5 cm behind the tips), 0.095 m

# -- scene -------------------------------------------------------------------------------------------
TABLE_X, TABLE_Y, TABLE_HEIGHT = (-0.25, 0.85), (-0.65, 0.65), 0.75
#: the table top, 0.2 m below the arm bases: each arm stands on a pedestal (pointing its gripper down, an
#: RM75 reaches 0.47 m out at most with the wrist at shoulder height, less above it)
TABLE_TOP = -0.2
PEDESTAL = (0.09, 0.09)  # half sizes x, y of the pedestal under each base
PHYSICS_DT = 0.002
#: fixed cameras: name -> (position, look-at target, fovy deg); ``front`` faces the robot across the table.
#: Each gripper carries one more, ``<side>_wrist``.
CAMERAS = {
    "front": ((1.4, 0.0, 1.1), (0.15, 0.0, 0.02), 42.0),
    "top": ((0.3, 0.0, 1.4), (0.36, 0.0, -0.2), 45.0),
    "behind": ((-0.5, 0.0, 0.75), (0.4, 0.0, -0.15), 55.0),
}

# -- lift-bag: a duffel bag with a handle on top at each end ----------------------------------------
BAG = (0.08, 0.2, 0.06)  # half sizes of the body: depth x, length y (between the arms), height z
BAG_HANDLE_Y = 0.15  # handle bars' centres at +-this along the bag's length
BAG_HANDLE = (0.035, 0.065, 0.008)  # bar half length (along x), height of the bar above the top, radius
BAG_MASS = 0.5

# -- pull-box: a box behind a rope with a ball at each end --------------------------------------
BOX = (0.05, 0.08, 0.05)  # half sizes
BOX_MASS = 0.5
ROPE_SEGMENTS, ROPE_SEGMENT, ROPE_RADIUS, ROPE_MASS = 12, 0.04, 0.009, 0.12  # 0.48 m of 18 mm rope, 120 g
KNOB = 0.018  # radius of the ball at each end of the rope (a ball does not wedge the fingers apart as it turns)
KNOB_MASS = 0.02


def urdf_path(variant: str = "b"):
    """The committed RM75 model (the file the ``realman`` embodiment loads)."""
    return resources.files("cogrobot") / "assets" / "realman" / f"rm75_{variant}.urdf"


def read_arm(text: str) -> list[dict]:
    """The joints of a serial URDF chain in order: name, origin ``xyz``/``rpy``, ``axis``, ``range``."""
    out = []
    for j in ET.fromstring(text).findall("joint"):
        origin, axis, limit = j.find("origin"), j.find("axis"), j.find("limit")
        out.append(
            {
                "name": j.get("name"),
                "xyz": np.array([float(v) for v in origin.get("xyz", "0 0 0").split()]),
                "rpy": [float(v) for v in origin.get("rpy", "0 0 0").split()],
                "axis": [float(v) for v in axis.get("xyz", "1 0 0").split()],
                "range": [float(limit.get("lower")), float(limit.get("upper"))],
            }
        )
    return out


def rpy_matrix(rpy) -> np.ndarray:
    """(3, 3) rotation of URDF roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _spread_mass(geoms: list, volumes: list[float], mass: float) -> None:
    total = sum(volumes)
    for g, v in zip(geoms, volumes):
        g.mass = mass * v / total


def _add_arm(spec, side: str, joints: list[dict]) -> None:
    """One RM75 arm from its URDF joints, its gripper, sites, actuators; names ``<side>/...``."""
    import mujoco

    cap, cyl, box = mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_BOX
    grey, dark = [0.85, 0.86, 0.88, 1], [0.25, 0.27, 0.3, 1]
    base = spec.worldbody.add_body(name=f"{side}/base_link", pos=[0, BASE_Y[side], 0])
    base.add_geom(type=cyl, size=[0.06, 0.01, 0], pos=[0, 0, 0.01], rgba=dark, contype=0, conaffinity=0)
    half = joints[0]["xyz"] / 2
    base.add_geom(type=cap, fromto=[0, 0, 0, *half], size=[LINK_RADIUS[0], 0, 0], rgba=grey, contype=0, conaffinity=0)
    parent = base
    for i, j in enumerate(joints):
        rot = rpy_matrix(j["rpy"])
        body = parent.add_body(name=f"{side}/link{i + 1}", pos=j["xyz"], quat=mat2quat(rot), gravcomp=1.0)
        body.add_joint(
            name=f"{side}/{j['name']}",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=j["axis"],
            range=j["range"],
            armature=ARMATURE[i],
            damping=TORQUE[i] / MAX_SPEED[i],
        )
        r = LINK_RADIUS[i]
        back = -(rot.T @ j["xyz"]) / 2  # half-way back to the parent's origin, in this link's frame
        kw = {"contype": 2, "conaffinity": 1, "rgba": grey}
        geoms = [body.add_geom(type=cyl, size=[r * 1.05, r * 0.9, 0], rgba=dark, contype=2, conaffinity=1)]
        vols = [math.pi * (r * 1.05) ** 2 * 1.8 * r]
        for end in (back, joints[i + 1]["xyz"] / 2 if i + 1 < len(joints) else None):
            if end is not None and np.linalg.norm(end) > 1e-9:
                geoms.append(body.add_geom(type=cap, fromto=[0, 0, 0, *end], size=[r, 0, 0], **kw))
                vols.append(math.pi * r * r * np.linalg.norm(end) + 4 / 3 * math.pi * r**3)
        _spread_mass(geoms, vols, LINK_MASS[i])
        spec.add_actuator(
            name=f"{side}/{j['name']}",
            target=f"{side}/{j['name']}",
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
            ctrlrange=j["range"],
            forcerange=[-TORQUE[i], TORQUE[i]],
        ).set_to_position(kp=KP[i], kv=KV[i])
        parent = body
    flange = parent
    flange.add_site(name=f"cogrobot_{side}_flange", pos=[0, 0, 0], size=[0.005, 0, 0], rgba=[0, 0, 0, 0])
    flange.add_site(name=f"cogrobot_{side}_ee", pos=[0, 0, GRIP_OFFSET], size=[0.005, 0, 0], rgba=[0, 0, 0, 0])
    # a wrist camera beside the palm, looking out of the gripper between the fingers (its -z = the flange's +z)
    flange.add_camera(name=f"{side}_wrist", pos=[-0.055, 0, 0.03], xyaxes=[0, 1, 0, 1, 0, 0], fovy=75.0)
    flange.add_geom(
        name=f"{side}/palm",
        type=box,
        size=PALM,
        pos=[0, 0, PALM[2]],
        rgba=dark,
        mass=PALM_MASS,
        contype=1,
        conaffinity=1,
        **STIFF,
    )
    for k, sign in enumerate((1.0, -1.0)):
        finger = flange.add_body(name=f"{side}/finger{k}", pos=[0, 0, 2 * PALM[2]], gravcomp=1.0)
        name = f"{side}/finger{k}"
        finger.add_joint(
            name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, sign, 0], range=[0, FINGER_STROKE], armature=0.05
        )
        finger.add_geom(
            name=name,
            type=box,
            size=FINGER,
            pos=[0, sign * FINGER[1], FINGER[2]],
            rgba=[0.15, 0.15, 0.17, 1],
            mass=FINGER_MASS,
            friction=[1.5, 0.01, 0.0001],
            condim=4,
            contype=1,
            conaffinity=1,
            **STIFF,
        )
    # one actuator drives finger0; an equality couples finger1 to it, as a parallel gripper's linkage does
    spec.add_actuator(
        name=f"{side}/gripper",
        target=f"{side}/finger0",
        trntype=mujoco.mjtTrn.mjTRN_JOINT,
        ctrlrange=[0, FINGER_STROKE],
        forcerange=[-FINGER_FORCE, FINGER_FORCE],
    ).set_to_position(kp=FINGER_KP, kv=FINGER_KV)
    spec.add_equality(
        type=mujoco.mjtEq.mjEQ_JOINT,
        name1=f"{side}/finger1",
        name2=f"{side}/finger0",
        data=[0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0],
    )
    spec.add_exclude(bodyname1=f"{side}/finger0", bodyname2=f"{side}/finger1")


def _add_table(spec) -> None:
    import mujoco

    box = mujoco.mjtGeom.mjGEOM_BOX
    (x0, x1), (y0, y1), h, top = TABLE_X, TABLE_Y, TABLE_HEIGHT, TABLE_TOP
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[3, 3, 0.1],
        pos=[0, 0, top - h],
        rgba=[0.42, 0.44, 0.47, 1],
    )
    spec.worldbody.add_geom(
        name="table",
        type=box,
        size=[(x1 - x0) / 2, (y1 - y0) / 2, 0.02],
        pos=[(x0 + x1) / 2, (y0 + y1) / 2, top - 0.02],
        rgba=[0.62, 0.5, 0.38, 1],
        friction=[0.6, 0.005, 0.0001],
        **STIFF,
    )
    for lx in (x0 + 0.05, x1 - 0.05):
        for ly in (y0 + 0.05, y1 - 0.05):
            spec.worldbody.add_geom(
                type=box,
                size=[0.025, 0.025, (h - 0.04) / 2],
                pos=[lx, ly, top - 0.04 - (h - 0.04) / 2],
                rgba=[0.35, 0.28, 0.2, 1],
                contype=0,
                conaffinity=0,
            )
    spec.worldbody.add_geom(  # a wall behind the robot: the front camera sees it instead of the void
        name="wall",
        type=box,
        size=[0.01, 2.0, 1.2],
        pos=[x0 - 0.5, 0, top - h + 1.2],
        rgba=[0.72, 0.75, 0.78, 1],
        contype=0,
        conaffinity=0,
    )
    for side in SIDES:
        spec.worldbody.add_geom(
            name=f"{side}/pedestal",
            type=box,
            size=[*PEDESTAL, -top / 2],
            pos=[0, BASE_Y[side], top / 2],
            rgba=[0.3, 0.31, 0.34, 1],
            **STIFF,
        )


def _add_bag(spec) -> None:
    """A free ``bag`` body: the bag and two handles (posts + a bar along x), named ``bag``, ``bag/handle<k>``."""
    import mujoco

    cap = mujoco.mjtGeom.mjGEOM_CAPSULE
    bag = spec.worldbody.add_body(name="bag", pos=[0.35, 0, TABLE_TOP + BAG[2]])
    bag.add_freejoint(name="bag")
    cloth = [0.2, 0.38, 0.62, 1]
    body = bag.add_geom(
        name="bag", type=mujoco.mjtGeom.mjGEOM_BOX, size=BAG, rgba=cloth, friction=[0.8, 0.005, 1e-4], **STIFF
    )
    geoms, vols = [body], [8 * BAG[0] * BAG[1] * BAG[2]]
    hx, hz, hr = BAG_HANDLE
    for k, y in enumerate((BAG_HANDLE_Y, -BAG_HANDLE_Y)):
        top = BAG[2] + hz
        for x in (-hx, hx):
            geoms.append(
                bag.add_geom(
                    type=cap,
                    fromto=[x, y, BAG[2] - 0.01, x, y, top],
                    size=[hr, 0, 0],
                    rgba=[0.1, 0.1, 0.12, 1],
                    **STIFF,
                )
            )
            vols.append(math.pi * hr * hr * (hz + 0.01))
        geoms.append(
            bag.add_geom(
                name=f"bag/handle{k}",
                type=cap,
                fromto=[-hx, y, top, hx, y, top],
                size=[hr, 0, 0],
                rgba=[0.1, 0.1, 0.12, 1],
                friction=[1.2, 0.01, 1e-4],
                **STIFF,
            )
        )
        vols.append(math.pi * hr * hr * 2 * hx)
    _spread_mass(geoms, vols, BAG_MASS)


def _add_box_and_rope(spec) -> None:
    """A free ``box`` and a rope along y: a free end ball ``rope/knob0``, segments on ball joints, ``rope/knob1``."""
    import mujoco

    box = spec.worldbody.add_body(name="box", pos=[0.4, 0, TABLE_TOP + BOX[2]])
    box.add_freejoint(name="box")
    box.add_geom(
        name="box",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=BOX,
        rgba=[0.78, 0.32, 0.18, 1],
        mass=BOX_MASS,
        friction=[0.5, 0.005, 1e-4],
        **STIFF,
    )
    rope_kw = {"contype": 4, "conaffinity": 1, "rgba": [0.92, 0.82, 0.3, 1], "friction": [0.8, 0.005, 1e-4], **STIFF}
    knob_kw = {**rope_kw, "rgba": [0.15, 0.55, 0.3, 1], "friction": [1.2, 0.01, 1e-4], "mass": KNOB_MASS}
    # the rope lies along -y from the left knob; each body's origin is at the joint to its parent
    first = spec.worldbody.add_body(name="rope/knob0", pos=[0.25, 0.3, TABLE_TOP + KNOB])
    first.add_freejoint(name="rope")
    first.add_geom(name="rope/knob0", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[KNOB, 0, 0], **knob_kw)
    seg_mass = ROPE_MASS / ROPE_SEGMENTS
    parent, at = first, -KNOB
    for k in range(ROPE_SEGMENTS):
        body = parent.add_body(name=f"rope/seg{k}", pos=[0, at, 0])
        body.add_joint(name=f"rope/seg{k}", type=mujoco.mjtJoint.mjJNT_BALL, damping=0.002, armature=1e-5)
        body.add_geom(
            name=f"rope/seg{k}",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            fromto=[0, 0, 0, 0, -ROPE_SEGMENT, 0],
            size=[ROPE_RADIUS, 0, 0],
            mass=seg_mass,
            **rope_kw,
        )
        parent, at = body, -ROPE_SEGMENT
    last = parent.add_body(name="rope/knob1", pos=[0, at, 0])
    last.add_joint(name="rope/knob1", type=mujoco.mjtJoint.mjJNT_BALL, damping=0.002, armature=1e-5)
    last.add_geom(name="rope/knob1", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[KNOB, 0, 0], pos=[0, -KNOB, 0], **knob_kw)


ROPE_LENGTH = 4 * KNOB + ROPE_SEGMENTS * ROPE_SEGMENT  # ball to ball, outer ends


#: task -> what adds its objects to the scene
TASK_OBJECTS = {"lift-bag": _add_bag, "pull-box": _add_box_and_rope}


def build_spec(task: str):
    """The scene of ``task`` (a key of :data:`TASK_OBJECTS`) as a ``mujoco.MjSpec``."""
    import mujoco

    if task not in TASK_OBJECTS:
        raise ConfigError(f"realman scene: unknown task '{task}'; valid tasks: {choices(TASK_OBJECTS)}")

    spec = mujoco.MjSpec()
    spec.modelname = f"realman_{task}"
    spec.compiler.degree = False  # joint ranges are in radians, as in the URDF
    spec.option.timestep = PHYSICS_DT
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.6, 0.6, 0.6]
    spec.worldbody.add_light(pos=[0.3, 0, 2.0], dir=[0, 0, -1], diffuse=[0.5, 0.5, 0.5], castshadow=False)
    _add_table(spec)
    joints = read_arm(urdf_path().read_text())
    for side in SIDES:
        _add_arm(spec, side, joints)
    TASK_OBJECTS[task](spec)
    for name, (pos, target, fovy) in CAMERAS.items():
        spec.worldbody.add_camera(name=name, pos=pos, xyaxes=look_at(pos, target), fovy=fovy)
    return spec


def load_model(task: str, fast_render: bool = True):
    """The compiled MjModel of ``task``; ``fast_render``: no shadows, no multisampling."""
    model = build_spec(task).compile()
    if fast_render:
        model.vis.quality.shadowsize, model.vis.quality.offsamples = 0, 0
    return model
