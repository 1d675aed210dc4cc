"""What the MuJoCo two-arm simulators (``aloha``, ``realman``) share: reading an arm's joints and grip point,
its damped-least-squares IK, rendering the observation (the camera plus any ``extra_cameras``), closing
the renderer, and the config fields of both (:class:`MujocoArmsConfig`: a plugin's ``Config`` adds ``task``
and ``camera``, whose choices are its own).

A simulator using it sets ``self.model``, ``self.data``, ``self._renderer`` (a ``mujoco.Renderer`` or None),
``self._qadr[side]`` (the arm's qpos addresses), ``self.layout``, ``self.failure``, a site
``cogrobot_<side>_ee`` per arm, and implements ``joint_names(side)`` and ``grip_opening(side)``.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from cogrobot.core import ComponentConfig, Observation


class MujocoArmsConfig(ComponentConfig):
    """The rendering and episode fields every MuJoCo two-arm simulator has."""

    extra_cameras: list[str] = Field(
        [],
        description="More cameras rendered every step into Observation.views, by name, in this order (any of "
        "the scene's cameras but the observation camera, e.g. the wrist cameras; each costs one more render a "
        "step); [] = the observation camera only.",
    )
    image_size: int = Field(64, ge=16, le=1024, description="Rendered image height and width in pixels.")
    horizon: int = Field(500, ge=1, description="Steps after which an episode is cut off.")
    render: bool = Field(True, description="Render the camera image every step (off: images are black).")
    fast_render: bool = Field(
        True, description="Render without shadows and multisampling (much faster on a CPU renderer)."
    )


class MujocoArms:
    """Mixin for a :class:`cogrobot.core.Simulator` over one MuJoCo model with two arms (see the module)."""

    def arm_qpos(self, side: str) -> np.ndarray:
        return self.data.qpos[self._qadr[side]].astype(np.float64).copy()

    def ee_pose(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """Grip point (3,) and gripper frame (3, 3) in the world frame."""
        sid = self.model.site(f"cogrobot_{side}_ee").id
        return self.data.site_xpos[sid].copy(), self.data.site_xmat[sid].reshape(3, 3).copy()

    def arm_ik(self, side: str):
        from cogrobot.sim.mjik import SiteIK

        return SiteIK(self.model, self.data, self.joint_names(side), f"cogrobot_{side}_ee", rot_weight=0.5)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def _observation(self) -> Observation:
        s, r = self.config.image_size, self._renderer
        views = {}
        if r is not None:
            r.update_scene(self.data, camera=self.config.camera)
            image = r.render().copy()
            for cam in self.config.extra_cameras:  # [] by default: nothing more is rendered
                r.update_scene(self.data, camera=cam)
                views[cam] = r.render().copy()
        else:
            image = np.zeros((s, s, 3), np.uint8)
            views = {cam: np.zeros((s, s, 3), np.uint8) for cam in self.config.extra_cameras}
        qpos = self.layout.join(
            self.arm_qpos("left"), [self.grip_opening("left")], self.arm_qpos("right"), [self.grip_opening("right")]
        )
        extras = {"failure": self.failure} if self.failure else {}
        return Observation(image=image, qpos=qpos, extras=extras, views=views)
