"""The ``oracle`` teacher: exact trajectory fields from the simulator's geometry sidecar.

Every query pixel is lifted to 3D with the rendered depth and the camera pose,
attached to the body the segmentation says it lies on, and carried through
the clip by that body's rigid motion (sidecar body poses). The result is the
ground-truth trajectory (through occlusions too), fitted with the same spline
as every teacher; visibility comes from a depth and body-id test in each frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wam4d.configtools import field
from wam4d.errors import Wam4dError
from wam4d.extract import bspline
from wam4d.extract.fields import (
    FieldConfig,
    FieldTeacher,
    TrajectoryField,
    project,
    query_grid,
    rays,
    rotate_each,
    scene_normalisation,
    transform,
)
from wam4d.extract.teacher import Clip


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` of unit quaternions ``[..., 4]`` (w, x, y, z)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def lookup(images: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-pixel values of ``images [F, H, W]`` at ``uv [F, P, 2]`` (frame by frame) and an in-bounds mask."""
    f, h, w = images.shape[:3]
    x = np.rint(uv[..., 0]).astype(np.int64)
    y = np.rint(uv[..., 1]).astype(np.int64)
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    frame = np.arange(f).reshape(f, *([1] * (uv.ndim - 2)))
    return images[frame, np.clip(y, 0, h - 1), np.clip(x, 0, w - 1)], inside


def valid_depth(depth: np.ndarray, max_depth: float) -> np.ndarray:
    return np.isfinite(depth) & (depth > 0) & (depth < max_depth)


@dataclass(frozen=True)
class OracleConfig(FieldConfig):
    depth_tolerance: float = field(0.03, min=0.0, doc="relative depth gap that still counts as visible")
    max_depth: float = field(100.0, min=0.0, doc="depths at or beyond this (metres) are background")


class OracleTeacher(FieldTeacher):
    """Ground-truth trajectory fields of simulator data (needs the geometry sidecar)."""

    name = "oracle"
    Config = OracleConfig
    needs_geometry = True

    def field(self, clip: Clip) -> TrajectoryField:
        g = clip.geometry
        if g is None:
            raise Wam4dError(f"teacher oracle: episode {clip.episode} camera {clip.camera} has no "
                             "geometry sidecar; collect with collect.sidecar: true")
        cfg = self.config
        n, h, w = g.depth.shape
        K = np.asarray(g.K, dtype=np.float64)
        uv = query_grid(h, w, cfg.query_stride)
        ray = rays(uv, K)  # [Q, 3]
        T_wc = np.asarray(g.T_world_cam, dtype=np.float64)
        T_cw = np.linalg.inv(T_wc)
        R_b = quat_to_matrix(g.body_quat)  # [F, B, 3, 3]
        p_b = np.asarray(g.body_pos, dtype=np.float64)
        seg_all = g.segmentation
        valid0 = (seg_all[0] >= 0) & valid_depth(g.depth[0], cfg.max_depth)
        scale, origin = scene_normalisation(g.depth[0], K, valid0)
        times = clip.frame_times()
        q = len(uv)
        control = np.zeros((n, q, bspline.NUM_CONTROL, 3), np.float32)
        conf = np.zeros((n, q, bspline.NUM_CONTROL), np.float32)
        valid = np.zeros((n, q), bool)
        visible = np.zeros((n, q, n), bool)
        tracks = np.zeros((n, q, n, 2), np.float32)
        for s in range(n):
            d = g.depth[s, uv[:, 1], uv[:, 0]].astype(np.float64)
            body = seg_all[s, uv[:, 1], uv[:, 0]].astype(np.int64)
            ok = (body >= 0) & valid_depth(d, cfg.max_depth)
            b = np.where(ok, body, 0)
            x_world = transform(T_wc[s], ray * np.where(ok, d, 1.0)[:, None])
            local = rotate_each(np.swapaxes(R_b[s, b], -1, -2), x_world - p_b[s, b])
            traj_w = rotate_each(R_b[:, b], local[None]) + p_b[:, b]  # [F(t), Q, 3]
            traj_c0 = transform(T_cw[0], traj_w) / scale
            cam_t = transform(T_cw, traj_w)
            pix, z = project(cam_t, K)
            dt, inside = lookup(g.depth, pix)
            st, _ = lookup(seg_all, pix)
            seen = inside & (z > 0) & (st == b) & (np.abs(dt - z) <= cfg.depth_tolerance * z)
            seen[s] = True
            ctrl, cf = bspline.fit(times, np.moveaxis(traj_c0, 0, 1), smoothness=cfg.smoothness)
            control[s], conf[s], valid[s] = ctrl, cf, ok
            visible[s] = seen.T & ok[:, None]
            tracks[s] = np.moveaxis(pix, 0, 1)
        return TrajectoryField(times=times, query_uv=uv, image_size=(h, w), control=control,
                               confidence=conf, valid=valid, visible=visible, tracks_uv=tracks,
                               scale=scale, origin=origin, metric=True, K=K, cam_from_first=T_cw @ T_wc[0])
