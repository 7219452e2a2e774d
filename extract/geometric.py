"""The ``geometric`` teacher: trajectory fields from RGB, depth and intrinsics.

Dense optical flow (OpenCV DIS) between consecutive frames, forward and
backward; a flow vector is trusted where the two agree (forward-backward
consistency), otherwise the point counts as occluded and its track ends.
Tracks start at the query grid of every frame and are chained through the
clip in both directions, lifted to 3D with the depth at each frame, moved
into the first frame's camera coordinates and fitted with the clip's spline
(unobserved frames get zero weight, the smoothness penalty bridges them).

Moving cameras: the pose of every frame relative to the first is estimated
from 2D-3D correspondences (tracks of the first frame's query points against
their lifted 3D positions) with pycolmap's LO-RANSAC absolute pose and
refinement; moving objects are RANSAC outliers. With a static camera the
estimate stays at the identity (``camera_motion: static`` skips it).

Without depth (``depth: none``, or ``auto`` on a dataset without a sidecar)
the field lives in the image plane: x, y are pixel coordinates in image
widths from the image centre, z = 0; the fingerprint says so.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
from dataclasses import dataclass
from typing import Any, Literal

import cv2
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
    scene_normalisation,
    transform,
)
from wam4d.extract.oracle import valid_depth
from wam4d.extract.teacher import Clip

_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
            "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}
MIN_POSE_INLIERS = 24
POSE_POINTS = 400  # correspondences per absolute-pose estimate at most


@dataclass(frozen=True)
class GeometricConfig(FieldConfig):
    smoothness: float = field(0.03, min=0.0, doc="second-difference penalty of the spline fit (bridges lost tracks)")
    depth: Literal["auto", "sidecar", "none"] = field(
        "auto", doc="depth source: the geometry sidecar, none (image-plane field), auto = sidecar if present")
    camera_motion: Literal["estimate", "static"] = field(
        "estimate", doc="estimate each frame's camera pose (absolute-pose RANSAC) or assume a fixed camera")
    flow_preset: Literal["ultrafast", "fast", "medium"] = field("medium", doc="OpenCV DIS flow preset")
    fb_alpha: float = field(0.01, min=0.0, doc="forward-backward check: relative tolerance")
    fb_beta: float = field(0.5, min=0.0, doc="forward-backward check: absolute tolerance (px^2)")
    still_threshold: float = field(
        12.0, min=0.0, doc="grey-level change that counts as motion; flow farther than still_radius "
        "from any such change is set to zero (0 disables)")
    still_radius: int = field(8, min=0, doc="pixels around a detected change where flow is kept")
    depth_jump: float = field(0.03, min=0.0, doc="relative depth change per frame that ends a track")
    pose_max_error: float = field(1.0, min=0.01, doc="RANSAC reprojection threshold (px)")
    max_depth: float = field(100.0, min=0.0, doc="depths at or beyond this (metres) are background")
    seed: int = field(0, min=0, doc="RANSAC seed")


REMAP_ROWS = 32_000  # cv2.remap refuses maps of SHRT_MAX (32,767) rows or more


def sample(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image [H, W, C]`` at ``uv [..., 2]`` (border replicated); any number
    of points (a whole episode's tracks exceed what one remap call takes)."""
    flat = uv.reshape(-1, 1, 2).astype(np.float32)
    parts = [cv2.remap(image, c[..., 0], c[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
             for c in np.array_split(flat, max(1, -(-len(flat) // REMAP_ROWS)))]
    return np.concatenate(parts).reshape(*uv.shape[:-1], -1)


def changed(a: np.ndarray, b: np.ndarray, threshold: float, radius: int) -> np.ndarray:
    """Where anything can have moved between grey frames ``a`` and ``b`` [H, W] (float 0/1).

    Pixels farther than ``radius`` from any (slightly blurred) intensity change
    above ``threshold`` saw no motion: flow there is compression noise on
    textureless surfaces, and chaining it would make still points drift.
    """
    diff = cv2.absdiff(cv2.GaussianBlur(a, (0, 0), 1.0), cv2.GaussianBlur(b, (0, 0), 1.0))
    hit = (diff > threshold).astype(np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.dilate(hit, kernel).astype(np.float32)


def consistent(flow: np.ndarray, back: np.ndarray, alpha: float, beta: float) -> np.ndarray:
    """Pixels of ``flow``'s source frame whose flow the reverse flow undoes [H, W] (float 0/1)."""
    h, w = flow.shape[:2]
    gx = np.arange(w, dtype=np.float32)[None, :] + flow[..., 0]
    gy = np.arange(h, dtype=np.float32)[:, None] + flow[..., 1]
    b = cv2.remap(back, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    fx, fy, bx, by = flow[..., 0], flow[..., 1], b[..., 0], b[..., 1]
    err = (fx + bx) ** 2 + (fy + by) ** 2
    bound = alpha * (fx * fx + fy * fy + bx * bx + by * by) + beta
    inside = (gx >= 0) & (gx <= w - 1) & (gy >= 0) & (gy <= h - 1)
    return ((err < bound) & inside).astype(np.float32)


def closest_depth(depth: np.ndarray, uv: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """Depth at sub-pixel ``uv [P, 2]``: of the 4 surrounding pixels, the one nearest ``prior [P]``.

    Picking among the neighbours (rather than rounding) keeps a track near a
    depth edge on its own surface.
    """
    h, w = depth.shape
    x0 = np.clip(np.floor(uv[:, 0]).astype(np.int64), 0, w - 2)
    y0 = np.clip(np.floor(uv[:, 1]).astype(np.int64), 0, h - 2)
    cand = np.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]], -1)
    gap = np.abs(cand - prior[:, None])
    gap[~np.isfinite(gap)] = np.inf
    return cand[np.arange(len(uv)), gap.argmin(-1)]


def chain_tracks(flows: list[np.ndarray], masks: list[np.ndarray], query: np.ndarray, forward: bool,
                 depth: np.ndarray | None = None, depth_jump: float = 0.03, first_only: bool = False
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tracks of every frame's query points through the clip in one direction.

    ``flows[i]`` maps frame i to i+1 (forward) or frame i+1 to i (backward) and
    ``masks[i]`` is its consistency mask in its source frame. With ``depth``
    ``[F, H, W]`` each track carries its depth, and ends where that jumps by
    more than ``depth_jump`` (relative) from one frame to the next: it slid
    onto another surface. Returns positions ``[F(s), Q, F(t), 2]``, an
    observed flag ``[F(s), Q, F(t)]`` and depths ``[F(s), Q, F(t)]`` (NaN
    without depth), filled for t >= s (forward) or t <= s (backward).
    ``first_only`` (forward only) tracks just the first frame's points (F(s) = 1).
    """
    n, q = len(flows) + 1, len(query)
    m = 1 if first_only else n
    uv = np.zeros((m, q, n, 2), np.float32)
    seen = np.zeros((m, q, n), bool)
    dep = np.full((m, q, n), np.nan)
    pos = np.zeros((m, q, 2), np.float32)
    cur = np.full((m, q), np.nan)  # current depth of each track
    alive = np.zeros((m, q), bool)
    h, w = flows[0].shape[:2] if flows else (0, 0)
    qi = query.astype(np.int64)
    for t in (range(n) if forward else range(n - 1, -1, -1)):
        if t < m:
            pos[t], alive[t] = query, True
            uv[t, :, t], seen[t, :, t] = query, True
            if depth is not None:
                cur[t] = dep[t, :, t] = depth[t, qi[:, 1], qi[:, 0]]
        nxt = t + 1 if forward else t - 1
        if not 0 <= nxt < n:
            break
        rows = slice(0, min(t + 1, m)) if forward else slice(t, n)
        step = t if forward else t - 1
        p = pos[rows]
        ok = sample(masks[step], p)[..., 0] > 0.5
        p = p + sample(flows[step], p)
        ok &= (p[..., 0] >= 0) & (p[..., 0] <= w - 1) & (p[..., 1] >= 0) & (p[..., 1] <= h - 1)
        if depth is not None:
            prior = cur[rows]
            d = closest_depth(depth[nxt], p.reshape(-1, 2), prior.ravel()).reshape(prior.shape)
            ok &= np.abs(d - prior) <= depth_jump * np.abs(prior)
            cur[rows] = d
            dep[rows, :, nxt] = d
        alive[rows] &= ok
        pos[rows] = p
        uv[rows, :, nxt] = p
        seen[rows, :, nxt] = alive[rows]
    return uv, seen, dep


class GeometricTeacher(FieldTeacher):
    """Optical-flow tracks lifted with depth: a trajectory field without the simulator's poses."""

    name = "geometric"
    Config = GeometricConfig

    @property
    def needs_geometry(self) -> bool:  # type: ignore[override]
        return self.config.depth != "none"

    def resolve(self, *, has_geometry: bool) -> GeometricTeacher:
        if self.config.depth != "auto":
            return self
        return GeometricTeacher(dataclasses.replace(self.config, depth="sidecar" if has_geometry else "none"))

    def fingerprint(self) -> dict[str, Any]:
        fp = super().fingerprint()
        fp["field_space"] = "image_plane" if self.config.depth == "none" else "camera_3d"
        fp["depth_source"] = self.config.depth
        fp["libraries"] = {"opencv": cv2.__version__, "pycolmap": importlib.metadata.version("pycolmap")}
        return fp

    # -- flow and tracks ----------------------------------------------------
    def _flows(self, gray: list[np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """DIS flows between consecutive grey frames, forward and backward."""
        dis = cv2.DISOpticalFlow_create(_PRESETS[self.config.flow_preset])
        fwd = [dis.calc(gray[i], gray[i + 1], None) for i in range(len(gray) - 1)]
        bwd = [dis.calc(gray[i + 1], gray[i], None) for i in range(len(gray) - 1)]
        return fwd, bwd

    def _gate(self, gray: list[np.ndarray], fwd: list[np.ndarray], bwd: list[np.ndarray]) -> None:
        """Zero the flow far from any intensity change (still camera only)."""
        for i in range(len(fwd)):
            moved = changed(gray[i], gray[i + 1], self.config.still_threshold, self.config.still_radius)
            fwd[i] = fwd[i] * moved[..., None]
            bwd[i] = bwd[i] * moved[..., None]

    def _masks(self, fwd: list[np.ndarray], bwd: list[np.ndarray], backward: bool = True
               ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Forward-backward consistency masks of the forward (and backward) flows."""
        a, b = self.config.fb_alpha, self.config.fb_beta
        ok_f = [consistent(f, r, a, b)[..., None] for f, r in zip(fwd, bwd, strict=True)]
        ok_b = [consistent(r, f, a, b)[..., None] for f, r in zip(fwd, bwd, strict=True)] if backward else []
        return ok_f, ok_b

    def _camera_poses(self, uv: np.ndarray, seen: np.ndarray, x0: np.ndarray, ok0: np.ndarray,
                      K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Poses ``T_cam0_camt [F, 4, 4]`` from the first frame's tracks.

        A frame whose tracked first-frame points moved by less than the RANSAC
        threshold (median) keeps the identity: such a motion cannot be told
        from a still camera, and the static case stays exact.
        """
        n = uv.shape[2]
        poses = np.tile(np.eye(4), (n, 1, 1))
        if self.config.camera_motion == "static":
            return poses
        import pycolmap

        cam = pycolmap.Camera(model="PINHOLE", width=size[1], height=size[0],
                              params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        opts = pycolmap.AbsolutePoseEstimationOptions()
        opts.ransac.max_error = self.config.pose_max_error
        opts.ransac.random_seed = self.config.seed
        for t in range(1, n):
            use = np.flatnonzero(seen[0, :, t] & ok0)
            moved = np.linalg.norm(uv[0, use, t] - uv[0, use, 0], axis=-1)
            if len(use) and np.median(moved) < self.config.pose_max_error:
                poses[t] = np.eye(4)
                continue
            use = use[:: max(1, len(use) // POSE_POINTS)]
            res = None
            if len(use) >= MIN_POSE_INLIERS:
                res = pycolmap.estimate_and_refine_absolute_pose(
                    uv[0, use, t].astype(np.float64), x0[use], cam, opts)
            if res is None or res["num_inliers"] < MIN_POSE_INLIERS:
                poses[t] = poses[t - 1]  # too few correspondences: keep the last pose
                continue
            T = np.eye(4)
            T[:3] = res["cam_from_world"].matrix()
            poses[t] = np.linalg.inv(T)
        return poses

    # -- the field ----------------------------------------------------------
    def field(self, clip: Clip) -> TrajectoryField:
        cfg = self.config
        frames = clip.frames
        n, h, w = frames.shape[:3]
        g = clip.geometry
        if cfg.depth == "sidecar" and g is None:
            raise Wam4dError(f"teacher geometric: episode {clip.episode} camera {clip.camera} has no depth; "
                             "collect with collect.sidecar: true or set extract.teacher_args.depth: none")
        metric = cfg.depth != "none" and g is not None
        query = query_grid(h, w, cfg.query_stride).astype(np.float32)
        gray = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
        fwd, bwd = self._flows(gray)
        depth = np.asarray(g.depth) if metric else None
        poses = np.tile(np.eye(4), (n, 1, 1))
        if metric:
            K = np.asarray(g.K, dtype=np.float64)
            qi = query.astype(np.int64)
            ok_query = valid_depth(depth[:, qi[:, 1], qi[:, 0]], cfg.max_depth)  # [F, Q]
            if n > 1 and cfg.camera_motion == "estimate":
                # camera poses from the first frame's tracks on the ungated flow
                uv0, seen0, d0 = chain_tracks(fwd, self._masks(fwd, bwd, backward=False)[0], query, True, depth,
                                              cfg.depth_jump, first_only=True)
                x_first = rays(query, K) * np.where(ok_query[0], depth[0, qi[:, 1], qi[:, 0]], 1.0)[:, None]
                poses = self._camera_poses(uv0, seen0 & valid_depth(d0, cfg.max_depth), x_first,
                                           ok_query[0], K, (h, w))
        moving = not np.allclose(poses, np.eye(4))
        if not moving and cfg.still_threshold > 0 and n > 1:
            self._gate(gray, fwd, bwd)
        ok_f, ok_b = self._masks(fwd, bwd)
        uv_f, seen_f, d_f = chain_tracks(fwd, ok_f, query, True, depth, cfg.depth_jump)
        uv_b, seen_b, d_b = chain_tracks(bwd, ok_b, query, False, depth, cfg.depth_jump)
        later = np.arange(n)[None, None, :] >= np.arange(n)[:, None, None]  # t >= s
        uv = np.where(later[..., None], uv_f, uv_b)
        seen = np.where(later, seen_f, seen_b)
        d = np.where(later, d_f, d_b)
        times = clip.frame_times()
        if metric:
            ok = seen & valid_depth(d, cfg.max_depth)
            x_cam = rays(uv, K) * np.where(ok, d, 1.0)[..., None]  # in camera t
            x0 = transform(poses[None], np.moveaxis(x_cam, 2, 1)).swapaxes(1, 2) if moving else x_cam
            scale, origin = scene_normalisation(depth[0], K, valid_depth(depth[0], cfg.max_depth))
            pts = x0 / scale
        else:
            ok = seen
            ok_query = np.ones((n, len(query)), bool)
            centre = np.array([w / 2.0, h / 2.0], np.float32)
            pts = np.concatenate([(uv - centre) / w, np.zeros((*uv.shape[:-1], 1), np.float32)], -1)
            scale, origin = float(w), np.zeros(3)
        control, conf = bspline.fit(times, pts, ok.astype(np.float64), smoothness=cfg.smoothness)
        fitted = bspline.evaluate(control, times)  # [F(s), Q, F(t), 3]
        if metric:
            cam = fitted * scale
            if moving:
                cam = transform(np.linalg.inv(poses)[None], np.moveaxis(cam, 2, 1)).swapaxes(1, 2)
            proj, _ = project(cam, K)
        else:
            proj = fitted[..., :2] * w + centre
        tracks = np.where(ok[..., None], uv, proj).astype(np.float32)
        return TrajectoryField(times=times, query_uv=query.astype(np.int64), image_size=(h, w),
                               control=control.astype(np.float32), confidence=conf.astype(np.float32),
                               valid=ok_query, visible=ok & ok_query[..., None], tracks_uv=tracks,
                               scale=scale, origin=origin, metric=metric, K=K if metric else None,
                               cam_from_first=np.linalg.inv(poses) if metric else None)
