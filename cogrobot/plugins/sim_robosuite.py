"""Simulator ``robosuite``: robosuite 1.5's bimanual tasks driven by absolute joint-position targets.

Action (D,) = [left arm joints, left gripper opening, right arm joints, right gripper opening]
(D = 16 for two Pandas). With two robots, robot 0 is "left" and robot 1 "right" (as the front
camera sees them); a single bimanual robot (Baxter) uses its own left/right arms. Arm joints go
to robosuite's JOINT_POSITION controller in ``absolute`` mode; a gripper opening g in [0, 1]
becomes robosuite's gripper command 1 - 2g (-1 opens, +1 closes, 0 holds).

Images come from one camera at ``image_size`` x ``image_size``, the right way up (robosuite's
``IMAGE_CONVENTION = "opencv"``); with ``extra_cameras`` each of those is rendered too, into
``Observation.views``, by the same offscreen context and call as robosuite's camera observable.
robosuite's other observables are switched off (nothing reads them). The experts for each task are
in ``cogrobot.sim.robosuite_experts``.

``render_quality: fast`` (the default) draws the same scene with 22% of the triangles, once
instead of twice (a 64 px frame 5x less CPU on llvmpipe, a rendered step 2.1-2.2 physics steps
instead of 5.5-6.7: docs/simulation.md): visual-only meshes (every geom using them has contype =
conaffinity = 0) whose file has a decimated version under ``cogrobot/assets/robosuite_fast/``
(``scripts/make_fast_meshes.py``: the Panda links, the Panda hand and fingers, the Rethink
pedestal; listed with their sha256 in its ``manifest.json``) are loaded from it, and MuJoCo's
floor-reflection pass is off. Collision geoms, masses and inertias are untouched, so the physics
is bit-identical to ``full`` (tested); only the pixels change.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from cogrobot.core import ActionLayout, ComponentConfig, Observation, Simulator
from cogrobot.core.errors import ConfigError, PluginError, choices
from cogrobot.hookspecs import hookimpl
from cogrobot.sim.cameras import camera_names, check_cameras

#: task name -> (robosuite environment, instruction)
TASKS = {
    "two-arm-lift": ("TwoArmLift", "lift the pot by its two handles with both arms"),
    "two-arm-handover": ("TwoArmHandover", "pick up the hammer with one arm and hand it over to the other arm"),
    "two-arm-transport": ("TwoArmTransport", "move the object from one bin to the other bin with both arms"),
    "two-arm-peg-in-hole": ("TwoArmPegInHole", "insert the peg held by one arm into the hole held by the other arm"),
}
#: decimated visual meshes, at the robosuite asset's relative path (scripts/make_fast_meshes.py)
FAST_MESHES = Path(__file__).resolve().parent.parent / "assets" / "robosuite_fast"
ROBOTS = ("Panda", "Sawyer", "IIWA", "Jaco", "Kinova3", "UR5e", "Baxter")
BIMANUAL_ROBOTS = ("Baxter",)


def _joint_position_controller(kp: float) -> dict:
    """A robosuite composite controller config whose arms take absolute joint-position targets."""
    from robosuite.controllers import load_composite_controller_config

    cfg = load_composite_controller_config(controller="BASIC", robot="Panda")
    arm = {
        "type": "JOINT_POSITION",
        "input_type": "absolute",
        "kp": kp,
        "damping_ratio": 1.0,
        "impedance_mode": "fixed",
        "kp_limits": [0, 500],
        "damping_ratio_limits": [0, 10],
        "qpos_limits": None,
        "interpolation": None,
        "ramp_ratio": 0.2,
        "input_max": 1,
        "input_min": -1,
        "output_max": 0.05,
        "output_min": -0.05,
        "gripper": {"type": "GRIP"},
    }
    for side in ("right", "left"):
        cfg["body_parts"][side] = dict(arm)
    return cfg


@functools.cache
def fast_mesh_files(folder: Path = FAST_MESHES) -> dict[str, Path]:
    """robosuite asset path (relative to its ``models/assets``) -> decimated mesh file, from ``folder``'s
    ``manifest.json``; each file checked against the manifest's sha256 (a PluginError naming a missing or
    corrupt file)."""
    import hashlib
    import json
    import logging

    fix = "reinstall cogrobot, regenerate it with scripts/make_fast_meshes.py, or set render_quality=full"
    manifest = folder / "manifest.json"
    try:
        data = json.loads(manifest.read_text())
        meshes = {rel: (folder / entry["file"], entry["sha256"]) for rel, entry in data["meshes"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise PluginError(f"simulator 'robosuite': render_quality fast cannot read {manifest} ({exc}); {fix}") from None
    for path, digest in meshes.values():
        try:
            ok = hashlib.sha256(path.read_bytes()).hexdigest() == digest
        except OSError:
            raise PluginError(
                f"simulator 'robosuite': render_quality fast needs {path}, which is missing; {fix}"
            ) from None
        if not ok:
            raise PluginError(f"simulator 'robosuite': {path} is corrupt (its sha256 is not {manifest.name}'s); {fix}")
    import robosuite

    if data.get("robosuite") != robosuite.__version__:
        logging.getLogger(__name__).warning(
            "render_quality fast: the meshes in %s were made from robosuite %s's, this is robosuite %s",
            folder, data.get("robosuite"), robosuite.__version__,
        )  # fmt: skip
    return {rel: path for rel, (path, _) in meshes.items()}


def fast_visual_meshes(xml: str, assets: Path, files: dict[str, Path]) -> tuple[str, int]:
    """``xml`` (a robosuite model, mesh files resolved to the robosuite install) with each visual-only
    mesh that has a decimated version in ``files`` (:func:`fast_mesh_files`) loaded from there; and how
    many were swapped.

    ``assets`` is robosuite's ``models/assets`` folder. A mesh is visual-only when no geom that uses it
    can collide (contype and conaffinity both 0; robosuite's models set both on their visual geoms and
    use no default classes; a geom that leaves them to a default counts as colliding), so collisions
    never see the change.
    """
    import xml.etree.ElementTree as ET

    root = ET.fromstring(xml)
    collides = {
        g.get("mesh")
        for g in root.iter("geom")
        if g.get("mesh") is not None and (g.get("contype", "1") != "0" or g.get("conaffinity", "1") != "0")
    }
    assets, swapped = assets.resolve(), 0
    for mesh in root.iter("mesh"):
        file = mesh.get("file")
        if file is None or mesh.get("name") in collides:
            continue
        try:
            rel = Path(file).resolve().relative_to(assets).as_posix()
        except ValueError:
            continue
        if rel in files:
            mesh.set("file", str(files[rel]))
            swapped += 1
    return ET.tostring(root, encoding="unicode"), swapped


class RobosuiteSim(Simulator):
    """robosuite bimanual tasks (TwoArmLift, TwoArmHandover, TwoArmTransport, TwoArmPegInHole)."""

    name = "robosuite"
    tasks = {k: v[1] for k, v in TASKS.items()}
    has_geometry = True
    test_params = {"task": "two-arm-lift", "image_size": 32, "horizon": 50}

    class Config(ComponentConfig):
        task: Literal["two-arm-lift", "two-arm-handover", "two-arm-transport", "two-arm-peg-in-hole"] = Field(
            "two-arm-lift", description="Bimanual task."
        )
        robots: list[str] = Field(
            ["Panda", "Panda"], description="Two single-arm robots, or one bimanual robot (Baxter), by robosuite name."
        )
        env_configuration: Literal["opposed", "parallel"] = Field(
            "opposed", description="Placement of two single-arm robots (ignored for one bimanual robot)."
        )
        camera: str = Field("frontview", description="robosuite camera that renders the observation image.")
        extra_cameras: list[str] = Field(
            [],
            description="More robosuite cameras rendered every step into Observation.views, by name, in this order "
            "(two-arm tasks: birdview, agentview, sideview, robot0_eye_in_hand, robot1_eye_in_hand, ...; each "
            "costs one more render a step); [] = the observation camera only.",
        )
        image_size: int = Field(64, ge=16, le=1024, description="Rendered image height and width in pixels.")
        control_freq: int = Field(20, ge=1, le=500, description="Control steps per simulated second.")
        horizon: int = Field(400, ge=1, description="Steps after which an episode is cut off.")
        kp: float = Field(150.0, gt=0, le=500, description="Joint-position controller stiffness.")
        render: bool = Field(True, description="Render the camera image every step (off: images are black).")
        fast_render: bool = Field(
            True,
            description="Render without shadows and multisampling (about 10x faster "
            "on a CPU renderer; small images barely change).",
        )
        render_quality: Literal["fast", "full"] = Field(
            "fast",
            description="fast: decimated visual meshes of the Panda arms, grippers and pedestals (22% of the "
            "triangles) and no floor reflection (drawn once, not twice): a frame about 5x less CPU on llvmpipe, "
            "physics bit-identical; full: robosuite's own meshes and the floor reflection (the images before).",
        )

    def __init__(self, config=None):
        super().__init__(config)
        cfg = self.config
        bad = [r for r in cfg.robots if r not in ROBOTS]
        if bad:
            raise ConfigError(f"simulator 'robosuite': unknown robot '{bad[0]}'; valid robots: {choices(ROBOTS)}")
        bimanual = len(cfg.robots) == 1 and cfg.robots[0] in BIMANUAL_ROBOTS
        if not bimanual and (len(cfg.robots) != 2 or any(r in BIMANUAL_ROBOTS for r in cfg.robots)):
            raise ConfigError(
                f"simulator 'robosuite': robots must be two of {choices(set(ROBOTS) - set(BIMANUAL_ROBOTS))}"
                f" or one of {choices(BIMANUAL_ROBOTS)}, got {cfg.robots}"
            )
        from cogrobot.sim.gl import prepare_gl

        prepare_gl()
        try:
            import robosuite
            import robosuite.macros as macros
        except ImportError as exc:
            raise PluginError(
                f"simulator 'robosuite' needs robosuite 1.5 (pip install 'cogrobot[sim]'): {exc}"
            ) from None
        macros.IMAGE_CONVENTION = "opencv"
        import logging

        logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
        from robosuite.environments.base import REGISTERED_ENVS

        env_cls = REGISTERED_ENVS[TASKS[cfg.task][0]]
        # robosuite.make(name, ...) is env_cls(...); made in two steps to put the fast meshes into the XML
        # it compiles in __init__ (its XML processors start with self.edit_model_xml, looked up on the instance)
        self.env = env_cls.__new__(env_cls)
        self.fast_meshes = 0
        if cfg.render_quality == "fast":
            assets, resolve = Path(robosuite.__file__).parent / "models" / "assets", self.env.edit_model_xml
            files = fast_mesh_files()

            def edit_model_xml(xml: str) -> str:
                xml, self.fast_meshes = fast_visual_meshes(resolve(xml), assets, files)
                return xml

            self.env.edit_model_xml = edit_model_xml
        self.env.__init__(
            robots=list(cfg.robots),
            env_configuration="single-robot" if bimanual else cfg.env_configuration,
            controller_configs=_joint_position_controller(cfg.kp),
            has_renderer=False,
            has_offscreen_renderer=cfg.render,
            use_camera_obs=cfg.render,
            camera_names=[cfg.camera],
            camera_heights=cfg.image_size,
            camera_widths=cfg.image_size,
            hard_reset=False,
            control_freq=cfg.control_freq,
            horizon=cfg.horizon,
            ignore_done=True,
            reward_shaping=False,
            seed=0,
        )
        if cfg.render and cfg.fast_render:
            quality = self.env.sim.model._model.vis.quality
            quality.shadowsize, quality.offsamples = 0, 0
            ctx = self.env.sim._render_context_offscreen  # rebuild its MjrContext with the new quality settings
            ctx.gl_ctx.make_current()
            ctx.con.free()
            ctx._set_mujoco_context_and_buffers()
        if cfg.render and cfg.render_quality == "fast":
            import mujoco

            # the floor's mirror pass draws every visible geom a second time (reflectance 0.01: faint)
            self.env.sim._render_context_offscreen.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        # robosuite updates ~26 proprioceptive and object observables at every physics substep (25 per
        # control step); nothing here reads them (state comes from data.qpos): only the camera stays on
        for name in self.env.observation_names:
            if name != f"{cfg.camera}_image":
                self.env.modify_observable(name, "enabled", False)
        try:
            cams = camera_names(self.env.sim.model._model)
            check_cameras("robosuite", cfg.camera, list(cfg.extra_cameras), cams)
        except ConfigError:
            self.close()
            raise
        robots = self.env.robots
        #: arm name -> (robot, robosuite arm name)
        self.arms = (
            {"left": (robots[0], "left"), "right": (robots[0], "right")}
            if bimanual
            else {"left": (robots[0], robots[0].arms[0]), "right": (robots[1], robots[1].arms[0])}
        )
        self.model, self.data = self.env.sim.model._model, self.env.sim.data._data
        self._joint_names, self._qadr, self._grip = {}, {}, {}
        for side, (robot, arm) in self.arms.items():
            ids = robot._ref_joints_indexes_dict[arm]
            self._joint_names[side] = [self.model.joint(j).name for j in ids]
            self._qadr[side] = np.array([self.model.jnt_qposadr[j] for j in ids])
            gids = robot._ref_joints_indexes_dict.get(robot.get_gripper_name(arm), [])
            # TwoArmPegInHole welds peg and hole to gripperless hands: the gripper slot is then ignored
            self._grip[side] = (
                (np.array([self.model.jnt_qposadr[j] for j in gids]), self.model.jnt_range[gids]) if len(gids) else None
            )
        n = len(self._qadr["left"])
        self.layout = ActionLayout(left_arm=n, right_arm=len(self._qadr["right"]))
        self.failure: str | None = None
        self._obs = None
        self._steps = 0
        self._body_names: tuple[str, ...] | None = None

    # -- Simulator ---------------------------------------------------------------------------
    @property
    def instruction(self) -> str:
        return TASKS[self.config.task][1]

    @property
    def control_hz(self) -> float:
        return float(self.config.control_freq)

    @property
    def embodiment(self) -> str:
        return (
            "panda-pair"
            if list(self.config.robots) == ["Panda", "Panda"]
            else f"robosuite-{self.config.robots[0].lower()}"
        )

    def reset(self, seed: int) -> Observation:
        # reseed in place: robosuite's placement samplers and robot init noise hold this same generator
        self.env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        self._make_current()
        self._obs = self.env.reset()
        self.failure, self._steps = None, 0
        self._warnings = self._warning_count()
        return self._observation()

    def step(self, action: np.ndarray) -> Observation:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.layout.dim,):
            raise ValueError(f"robosuite action must have shape ({self.layout.dim},), got {action.shape}")
        if self.failure is not None:
            return self._observation()
        parts = self.layout.split(action)
        per_robot: dict[int, dict] = {}
        for side, (robot, arm) in self.arms.items():
            d = per_robot.setdefault(id(robot), {"robot": robot})
            d[arm] = parts[f"{side}_arm"]
            if self._grip[side] is not None:
                d[robot.get_gripper_name(arm)] = 1.0 - 2.0 * np.clip(parts[f"{side}_gripper"], 0.0, 1.0)
        vec = np.concatenate([d.pop("robot").create_action_vector(d) for d in per_robot.values()])
        self._make_current()
        try:
            self._obs, _, _, _ = self.env.step(vec)
        except Exception as exc:  # MuJoCo raises on a diverged state
            self.failure = f"simulation unstable at step {self._steps}: {type(exc).__name__}: {exc}"
            return self._observation()
        self._steps += 1
        if not (np.isfinite(self.data.qpos).all() and np.isfinite(self.data.qvel).all()):
            self.failure = f"simulation unstable at step {self._steps}: NaN or infinite state"
        elif self._warning_count() > self._warnings:
            self.failure = f"simulation unstable at step {self._steps}: MuJoCo warning {self._warning_names()}"
        return self._observation()

    def success(self) -> bool:
        return self.failure is None and bool(self.env._check_success())

    def expert(self):
        from cogrobot.sim.robosuite_experts import EXPERTS

        if self.config.task not in EXPERTS:
            raise ConfigError(
                f"simulator 'robosuite': no scripted expert for task '{self.config.task}' yet; "
                f"tasks with experts: {choices(EXPERTS)}"
            )
        return EXPERTS[self.config.task]()

    def geometry(self, cameras: list[str] | None = None):
        """Depth, body ids, body poses and cameras of the current state (see :meth:`Simulator.geometry`).

        One extra render per camera through robosuite's offscreen context (the one that rendered the
        observation, so the same geom groups are drawn), rows flipped like the observation images
        (``IMAGE_CONVENTION = "opencv"``).
        """
        import mujoco

        from cogrobot.sim.geometry import body_names, render_depth_and_body, scene_geometry

        if not self.config.render:
            raise ConfigError("simulator 'robosuite': geometry needs rendering (render: true)")
        ctx, s = self.env.sim._render_context_offscreen, self.config.image_size
        views = {}
        for cam in cameras or [self.config.camera]:
            ctx.gl_ctx.make_current()
            ctx.cam.type, ctx.cam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, self.model.camera(cam).id
            # the scene as robosuite's MjRenderContext.render builds it, then one segmentation draw
            mujoco.mjv_updateScene(
                self.model, self.data, ctx.vopt, ctx.pert, ctx.cam, mujoco.mjtCatBit.mjCAT_ALL, ctx.scn
            )
            views[cam] = render_depth_and_body(self.model, ctx.scn, ctx.con, mujoco.MjrRect(0, 0, s, s))
        if self._body_names is None:
            self._body_names = body_names(self.model)
        return scene_geometry(self.model, self.data, views, self._body_names)

    def close(self) -> None:
        if self.config.render and self.env.sim._render_context_offscreen is not None:
            ctx = self.env.sim._render_context_offscreen
            # robosuite frees its MuJoCo render context in whichever GL context is current: another
            # environment's, whose meshes and buffers went with it. Free ours while ours is current.
            ctx.gl_ctx.make_current()
            ctx.con.free()
        self.env.close()

    def _make_current(self) -> None:
        """Make this simulator's GL context current: robosuite renders into whichever is, and freeing another
        robosuite environment's context leaves none (its frames were then garbage)."""
        if self.config.render:
            self.env.sim._render_context_offscreen.gl_ctx.make_current()

    # -- state the experts and embodiments use ------------------------------------------------
    def _warning_count(self) -> int:
        return int(sum(w.number for w in self.data.warning))

    def _warning_names(self) -> str:
        import mujoco

        return ", ".join(mujoco.mjtWarning(i).name for i, w in enumerate(self.data.warning) if w.number) or "?"

    def joint_names(self, side: str) -> list[str]:
        return self._joint_names[side]

    def arm_qpos(self, side: str) -> np.ndarray:
        return self.data.qpos[self._qadr[side]].astype(np.float64).copy()

    def grip_opening(self, side: str) -> float:
        if self._grip[side] is None:
            return 0.0
        adr, rng = self._grip[side]
        frac = (np.abs(self.data.qpos[adr]) - np.abs(rng).min(axis=1)) / np.ptp(np.abs(rng), axis=1)
        return float(np.clip(frac.mean(), 0.0, 1.0))

    def ee_site(self, side: str) -> str:
        robot, arm = self.arms[side]
        return robot.gripper[arm].important_sites["grip_site"]

    def ee_pose(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        sid = self.model.site(self.ee_site(side)).id
        return self.data.site_xpos[sid].copy(), self.data.site_xmat[sid].reshape(3, 3).copy()

    def arm_ik(self, side: str):
        from cogrobot.sim.mjik import SiteIK

        return SiteIK(self.model, self.data, self._joint_names[side], self.ee_site(side))

    def _observation(self) -> Observation:
        s = self.config.image_size
        key = f"{self.config.camera}_image"
        image = self._obs[key] if self.config.render and key in self._obs else np.zeros((s, s, 3), np.uint8)
        qpos = self.layout.join(
            self.arm_qpos("left"), [self.grip_opening("left")], self.arm_qpos("right"), [self.grip_opening("right")]
        )
        extras = {"failure": self.failure} if self.failure else {}
        views = {}
        for cam in self.config.extra_cameras:  # [] by default: nothing more is rendered
            # robosuite's camera observable makes its image with this call, rows flipped for "opencv"
            views[cam] = (
                np.ascontiguousarray(self.env.sim.render(width=s, height=s, camera_name=cam)[::-1])
                if self.config.render
                else np.zeros((s, s, 3), np.uint8)
            )
        return Observation(image=np.ascontiguousarray(image, dtype=np.uint8), qpos=qpos, extras=extras, views=views)


@hookimpl
def register_simulators(register):
    register(RobosuiteSim)
