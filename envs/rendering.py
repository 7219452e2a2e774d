"""Offscreen MuJoCo rendering helpers shared by the environments.

Both benchmarks draw RGB, metric depth and per-pixel body ids with one
``mujoco.Renderer`` and describe their cameras as OpenCV pinholes; the
pieces every environment needs in the same way live here. ``update`` is the
environment's own scene update (camera, scene flags), called before each
render.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class CameraGeometry:
    """Pinhole camera of a rendered image: K [3,3] and camera-to-world [4,4] (OpenCV)."""

    K: np.ndarray
    T_world_cam: np.ndarray


def close_renderer(renderer: Any) -> None:
    """Close a ``mujoco.Renderer`` (None is fine); EGL teardown errors at exit are harmless."""
    if renderer is None:
        return
    try:
        renderer.close()
    except Exception:  # noqa: BLE001 - EGL teardown errors at exit are harmless
        pass


def render_depth(renderer: Any, update: Callable[[], Any]) -> np.ndarray:
    """Metric z-depth [H, W] float32 (metres along the optical axis) as the renderer draws it."""
    renderer.enable_depth_rendering()
    try:
        update()
        depth = renderer.render()
    finally:
        renderer.disable_depth_rendering()
    return depth.astype(np.float32)


def render_body_ids(renderer: Any, update: Callable[[], Any], geom_bodyid: np.ndarray) -> np.ndarray:
    """Body id per pixel [H, W] int32 as the renderer draws it; -1 where no geom is seen."""
    import mujoco

    renderer.enable_segmentation_rendering()
    try:
        update()
        seg = renderer.render()
    finally:
        renderer.disable_segmentation_rendering()
    obj_id, obj_type = seg[..., 0], seg[..., 1]
    body = np.full(obj_id.shape, -1, dtype=np.int32)
    is_geom = (obj_type == int(mujoco.mjtObj.mjOBJ_GEOM)) & (obj_id >= 0)
    body[is_geom] = geom_bodyid[obj_id[is_geom]]
    return body


def pinhole(model: Any, data: Any, camera: str, size: int, mj_to_cv: np.ndarray) -> CameraGeometry:
    """Intrinsics and camera-to-world pose of ``camera`` rendered square at ``size`` px.

    ``mj_to_cv`` maps the image's OpenCV axes (x right, y down, z forward) into
    MuJoCo's camera frame (x right, y up, z back), composed with any rotation the
    environment applies to the rendered image.
    """
    cam_id = model.camera(camera).id
    fovy = np.deg2rad(float(model.cam_fovy[cam_id]))
    f = 0.5 * size / np.tan(0.5 * fovy)
    c = 0.5 * size - 0.5  # pixel centres at integer coordinates (OpenCV)
    K = np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = data.cam_xmat[cam_id].reshape(3, 3) @ mj_to_cv
    T[:3, 3] = data.cam_xpos[cam_id]
    return CameraGeometry(K=K, T_world_cam=T)
