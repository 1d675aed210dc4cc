"""Scene geometry of a MuJoCo model: depth and body ids from one render, camera matrices, body poses.

Both simulator plugins render with MuJoCo's OpenGL renderer (``mujoco.Renderer`` for aloha,
robosuite's own offscreen context for robosuite); :func:`render_depth_and_body` takes the pieces
they share (model, scene, context, viewport), so both produce the same conventions:

- one extra render per camera with MuJoCo's segmentation flags: its colour buffer holds each
  pixel's geom (or site) id and its depth buffer the depth, read back together;
- depth linearised to metres along the optical axis, for either depth mapping the context uses
  (``mujoco.Renderer`` reads reversed Z, robosuite's context the classic one);
- ids mapped to body ids (``geom_bodyid``, ``site_bodyid``);
- rows flipped so row 0 is the top of the image, as the RGB observations are.

Cameras follow OpenCV: K with pixel centres at integer coordinates (cx = (W - 1) / 2) and a
world-from-camera pose with x right, y down, z forward (MuJoCo cameras look along their -z with
y up). robosuite's ``camera_utils.get_camera_intrinsic_matrix`` puts cx at W / 2, half a pixel
off this convention; its extrinsic matrix is the same as :func:`camera_extrinsics`.
"""

from __future__ import annotations

import numpy as np

from cogrobot.core.types import CameraGeometry, SceneGeometry

#: body id for pixels where nothing is drawn, and for pixels drawn by something without a body.
BACKGROUND, UNKNOWN = -1, -2
_CV_FROM_MJ = np.diag([1.0, -1.0, -1.0])


def camera_intrinsics(model, cam_id: int, height: int, width: int) -> np.ndarray:
    """(3, 3) float64 K of camera ``cam_id`` rendered at ``height`` x ``width`` (square pixels, fovy vertical)."""
    if np.any(np.asarray(model.cam_sensorsize[cam_id]) > 0):
        raise ValueError(
            f"camera '{model.camera(cam_id).name}' is defined by sensorsize/focal: only fovy cameras are supported"
        )
    f = 0.5 * height / np.tan(np.deg2rad(float(model.cam_fovy[cam_id])) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def camera_extrinsics(data, cam_id: int) -> np.ndarray:
    """(4, 4) float64 world-from-camera pose of camera ``cam_id`` with OpenCV axes."""
    out = np.eye(4)
    out[:3, :3] = np.asarray(data.cam_xmat[cam_id], np.float64).reshape(3, 3) @ _CV_FROM_MJ
    out[:3, 3] = data.cam_xpos[cam_id]
    return out


def body_poses(data) -> np.ndarray:
    """(B, 3, 4) float64 world-from-body ``[R | t]`` of every body, from ``data.xmat`` and ``data.xpos``."""
    n = len(data.xpos)
    out = np.empty((n, 3, 4))
    out[:, :, :3] = np.asarray(data.xmat).reshape(n, 3, 3)
    out[:, :, 3] = data.xpos
    return out


def body_names(model) -> tuple[str, ...]:
    return tuple(model.body(i).name for i in range(model.nbody))


def linear_depth(raw: np.ndarray, model, reversed_z: bool) -> np.ndarray:
    """OpenGL depth buffer values in [0, 1] -> float32 metres along the optical axis.

    ``reversed_z``: the context reads depth with ``mjDEPTH_ZEROFAR`` (1 at the near plane, as
    ``mujoco.Renderer`` sets it) instead of the classic mapping (0 at the near plane).
    """
    extent = float(model.stat.extent)
    near, far = float(model.vis.map.znear) * extent, float(model.vis.map.zfar) * extent
    d = raw.astype(np.float64)
    if reversed_z:  # as mujoco.Renderer: undo the reversed-Z projection
        zf, zn = np.float32(far), np.float32(near)
        c = -0.5 * float(-(zf + zn) / (zf - zn)) - 0.5
        dd = -0.5 * float(-(2 * zf * zn) / (zf - zn))
        return (dd / (d + c)).astype(np.float32)
    return (near / (1.0 - d * (1.0 - near / far))).astype(np.float32)


def render_depth_and_body(model, scene, context, rect, flip: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Render ``scene`` (already updated for the state and camera) once with segmentation colours.

    Returns depth (H, W) float32 metres and body (H, W) int16 ids (:data:`BACKGROUND`,
    :data:`UNKNOWN` for drawn objects that are neither geoms nor sites). Objects with alpha under 1
    are left out (the segmentation colours would draw them opaque; in the colour image they are
    invisible or see-through), so depth and ids describe the opaque surfaces, as the colour
    render's depth buffer does. ``flip`` turns OpenGL's bottom-up rows into top-down ones.
    """
    import mujoco

    h, w = rect.height, rect.width
    seg = np.empty((h, w, 3), np.uint8)
    raw = np.empty((h, w), np.float32)
    table = np.full(scene.ngeom + 1, BACKGROUND, np.int16)  # segid + 1 -> body (0 = nothing drawn)
    geom_t, site_t = int(mujoco.mjtObj.mjOBJ_GEOM), int(mujoco.mjtObj.mjOBJ_SITE)
    hidden = []
    for g in scene.geoms[: scene.ngeom]:
        if g.rgba[3] < 1:  # see-through in the colour image (robosuite hides sites with alpha < 0): not drawn here
            hidden.append((g, g.type))
            g.type = mujoco.mjtGeom.mjGEOM_NONE
        elif g.segid < 0:
            continue
        elif g.objtype == geom_t and 0 <= g.objid < model.ngeom:
            table[g.segid + 1] = model.geom_bodyid[g.objid]
        elif g.objtype == site_t and 0 <= g.objid < model.nsite:
            table[g.segid + 1] = model.site_bodyid[g.objid]
        else:
            table[g.segid + 1] = UNKNOWN
    flags = scene.flags
    old = flags[mujoco.mjtRndFlag.mjRND_SEGMENT], flags[mujoco.mjtRndFlag.mjRND_IDCOLOR]
    flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
    try:
        mujoco.mjr_render(rect, scene, context)
        mujoco.mjr_readPixels(seg, raw, rect, context)
    finally:
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT], flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = old
        for g, kind in hidden:
            g.type = kind
    # segid + 1 per pixel (0 = background), as mujoco.Renderer decodes it
    segid = seg[..., 0].astype(np.int32) | (seg[..., 1].astype(np.int32) << 8) | (seg[..., 2].astype(np.int32) << 16)
    body = table[np.minimum(segid, scene.ngeom)]
    depth = linear_depth(raw, model, int(context.readDepthMap) == int(mujoco.mjtDepthMap.mjDEPTH_ZEROFAR))
    if flip:
        depth, body = np.ascontiguousarray(depth[::-1]), np.ascontiguousarray(body[::-1])
    return depth, body


def scene_geometry(
    model, data, views: dict[str, tuple[np.ndarray, np.ndarray]], names: tuple[str, ...] | None = None
) -> SceneGeometry:
    """Assemble a :class:`SceneGeometry` from per-camera (depth, body) renders; ``names`` caches :func:`body_names`."""
    cams = {}
    for name, (depth, body) in views.items():
        cid = model.camera(name).id
        h, w = depth.shape
        cams[name] = CameraGeometry(
            depth=depth,
            body=body,
            intrinsics=camera_intrinsics(model, cid, h, w),
            extrinsics=camera_extrinsics(data, cid),
        )
    return SceneGeometry(cameras=cams, body_pose=body_poses(data), body_names=names or body_names(model))
