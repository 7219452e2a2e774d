"""Trajectory fields of a clip and the per-token teacher features derived from them.

A :class:`TrajectoryField` holds, for a grid of query pixels in *every* frame
of a clip, the trajectory of the 3D point seen there: ``K = 10`` B-spline
control points over clip time (see :mod:`wam4d.extract.bspline`) in the first
frame's camera coordinates divided by the scene scale (the mean distance of
the first frame's valid pixels from the camera, so the scene sits at unit
mean distance), plus a per-control-point confidence (>= 1), per-frame
visibility and 2D image tracks.

Per-pixel fields over whole episodes are O(F^2 H W); fields here use a query
grid (one point every ``query_stride`` pixels; 16 per 16-px token by default)
and clips of at most ``extract.clip_frames`` frames. Memory per clip of F
frames and Q query points: control points ``F*Q*30*4`` B, 2D tracks
``F*Q*F*8`` B, visibility ``F*Q*F`` B -- at F = 32, Q = 1024 (128 px) about
14 MiB, freed after the clip's features are computed.

Token features (:func:`token_features`) are functions of the trajectories
only, never of the frame a point is queried from, so that (1) tokens of a
static region are identical in every frame, (2) tokens on a moving object
change as different material passes under them, and (3) a token of the first
frame and the token of the last frame that sees the same physical points
carry the same feature. The dimensions, for ``nf`` Fourier frequencies::

    [0, 24 nf)      Fourier code of the positions at t = 0, 1/3, 2/3, 1
                    (control points P0, P3, P6, P9) relative to the scene
                    centroid: for each time, axis (x, y, z) and frequency w,
                    sin(w x) then cos(w x). Averaged over a token's points,
                    so the cosine similarity of two tokens is the mean of a
                    shift-invariant kernel between their trajectories.
    24 nf + 0..2    displacement X(1) - X(0) (scene units)
    24 nf + 3       path length of the trajectory over the clip (scene units)
    24 nf + 4       spread: RMS distance of the token's points at t = 0 from
                    their mean (scene units)
    24 nf + 5       mean log confidence of the control points
    24 nf + 6       occlusion fraction: share of clip frames a point is hidden
    24 nf + 7       valid fraction: share of the token's query points that
                    have a trajectory (0 = no depth / no surface: the token's
                    other features are then 0)

Invalid query points (no depth, no surface) are left out of every mean.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wam4d.configtools import ConfigError, field
from wam4d.errors import Wam4dError
from wam4d.extract import bspline
from wam4d.extract.teacher import Clip, Teacher

EXTRA_DIMS = 8
PATH_SAMPLES = 16


@dataclass
class TrajectoryField:
    """Trajectories of the query points of every frame of one clip."""

    times: np.ndarray  # [F] clip time of each frame
    query_uv: np.ndarray  # [Q, 2] int pixel (x, y) of each query point, the same in every frame
    image_size: tuple[int, int]  # (H, W)
    control: np.ndarray  # [F, Q, K, 3] control points, first-frame camera coords / scale
    confidence: np.ndarray  # [F, Q, K] >= 1
    valid: np.ndarray  # [F, Q] bool: the query point has a trajectory
    visible: np.ndarray  # [F, Q, F] bool: query (s, q) is seen in frame t
    tracks_uv: np.ndarray  # [F, Q, F, 2] pixel position in frame t (tracked, or projected)
    scale: float  # scene scale: metres per field unit
    origin: np.ndarray  # [3] scene centroid of the first frame, field units
    metric: bool  # False: image-plane field (x, y in image widths, z = 0)
    K: np.ndarray | None = None  # [3, 3] intrinsics of a metric field
    cam_from_first: np.ndarray | None = None  # [F, 4, 4] first-frame camera -> camera of frame t

    @property
    def num_frames(self) -> int:
        return int(self.control.shape[0])

    def positions(self, times: np.ndarray | None = None) -> np.ndarray:
        """Trajectory positions ``[F, Q, T, 3]`` (field units) at ``times`` (default: the frames)."""
        return bspline.evaluate(self.control, self.times if times is None else times)

    def image_positions(self, source: int, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Where the query points of frame ``source`` are at frame ``frame``, per the splines:
        pixel (x, y) ``[Q, 2]`` in that frame's camera, and whether in front of it ``[Q]``.

        Metric fields are scaled back to metres, moved into the camera of ``frame``
        (``cam_from_first``; a still camera when absent) and projected with ``K``;
        image-plane fields map back to pixels directly.
        """
        p = bspline.evaluate(self.control[source], self.times[frame])[:, 0].astype(np.float64)
        if not self.metric:
            h, w = self.image_size
            return p[:, :2] * self.scale + np.array([w / 2.0, h / 2.0]), np.ones(len(p), bool)
        if self.K is None:
            raise ValueError("a metric trajectory field needs its intrinsics K to project")
        cam = p * self.scale
        if self.cam_from_first is not None:
            cam = transform(np.asarray(self.cam_from_first[frame], np.float64), cam)
        uv, z = project(cam, np.asarray(self.K, np.float64))
        return uv, z > 1e-9


def query_grid(height: int, width: int, stride: int) -> np.ndarray:
    """Integer pixel (x, y) of the query points: the centre pixel of every stride x stride cell."""
    ys = np.arange(height // stride) * stride + stride // 2
    xs = np.arange(width // stride) * stride + stride // 2
    gy, gx = np.meshgrid(ys, xs, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.int64)


def rays(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame rays with z = 1 for pixels ``uv [..., 2]`` (OpenCV intrinsics)."""
    uv = np.asarray(uv, dtype=np.float64)
    x = (uv[..., 0] - K[0, 2]) / K[0, 0]
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def project(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``[..., 2]`` and depth ``[...]`` of camera-frame points."""
    z = points[..., 2]
    safe = np.where(np.abs(z) > 1e-9, z, 1e-9)
    u = K[0, 0] * points[..., 0] / safe + K[0, 2]
    v = K[1, 1] * points[..., 1] / safe + K[1, 2]
    return np.stack([u, v], axis=-1), z


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply rigid transform(s) ``T [..., 4, 4]`` to point sets ``[..., P, 3]``."""
    return points @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]


def rotate_each(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R[i] @ v[i]`` for stacks of rotations ``[..., 3, 3]`` and vectors ``[..., 3]``."""
    return (R * v[..., None, :]).sum(-1)


def scene_normalisation(depth0: np.ndarray, K: np.ndarray, valid0: np.ndarray) -> tuple[float, np.ndarray]:
    """Scene scale (mean distance of the valid first-frame pixels) and their centroid (field units)."""
    h, w = depth0.shape
    gy, gx = np.mgrid[0:h, 0:w]
    pts = rays(np.stack([gx, gy], axis=-1), K) * depth0[..., None]
    pts = pts[valid0]
    if len(pts) == 0:
        raise Wam4dError("first frame of the clip has no valid depth; cannot set the scene scale")
    scale = float(np.linalg.norm(pts, axis=-1).mean())
    return scale, pts.mean(0) / scale


def token_index(query_uv: np.ndarray, patch: int, width: int) -> np.ndarray:
    """Row-major token index of each query point on the ``patch`` grid."""
    return (query_uv[:, 1] // patch) * (width // patch) + query_uv[:, 0] // patch


def _point_features(fld: TrajectoryField, freqs: np.ndarray) -> np.ndarray:
    """Per query point features [F, Q, 24 nf + 6] (the spread and valid fraction come at pooling)."""
    knots = fld.control[:, :, bspline.KNOT_CONTROL, :] - fld.origin  # [F, Q, 4, 3]
    ang = knots[..., None] * freqs  # [F, Q, 4, 3, nf]
    code = np.stack([np.sin(ang), np.cos(ang)], axis=-1).reshape(*knots.shape[:2], -1)
    disp = fld.control[:, :, -1, :] - fld.control[:, :, 0, :]
    curve = bspline.evaluate(fld.control, np.linspace(0.0, 1.0, PATH_SAMPLES))
    path = np.linalg.norm(np.diff(curve, axis=2), axis=-1).sum(-1, keepdims=True)
    logconf = np.log(fld.confidence).mean(-1, keepdims=True)
    occl = 1.0 - fld.visible.mean(-1, keepdims=True)
    start = fld.control[:, :, 0, :]
    return np.concatenate([code, disp, path, start, logconf, occl], axis=-1)


def token_features(fld: TrajectoryField, patch: int, freqs: tuple[float, ...]) -> np.ndarray:
    """Per-token features ``[F, rows*cols, 24 nf + 8]`` float32 (layout in the module doc)."""
    h, w = fld.image_size
    n_tok = (h // patch) * (w // patch)
    freqs_arr = np.asarray(freqs, dtype=np.float64)
    pf = _point_features(fld, freqs_arr)
    n_code = 24 * len(freqs_arr)
    order = np.argsort(token_index(fld.query_uv, patch, w), kind="stable")
    per_token = len(order) // n_tok  # query points per token (the grids nest exactly)
    wgt = fld.valid[:, order].astype(np.float64).reshape(len(pf), n_tok, per_token)
    count = wgt.sum(-1)  # [F, N]
    denom = np.maximum(count, 1.0)

    def pool(x: np.ndarray) -> np.ndarray:  # [F, Q, D] -> mean over each token's valid points [F, N, D]
        x = x[:, order].reshape(len(x), n_tok, per_token, -1)
        return (x * wgt[..., None]).sum(2) / denom[..., None]

    mean = pool(pf)
    code, disp, path = mean[..., :n_code], mean[..., n_code:n_code + 3], mean[..., n_code + 3:n_code + 4]
    start_mean, logconf, occl = mean[..., n_code + 4:n_code + 7], mean[..., -2:-1], mean[..., -1:]
    start = pf[..., n_code + 4:n_code + 7]
    sq = pool((start**2).sum(-1, keepdims=True))[..., 0]
    spread = np.sqrt(np.maximum(sq - (start_mean**2).sum(-1), 0.0))[..., None]
    frac = (count / per_token)[..., None]
    out = np.concatenate([code, disp, path, spread, logconf, occl, frac], axis=-1)
    return out.astype(np.float32)


@dataclass(frozen=True)
class FieldConfig:
    """Options shared by the trajectory-field teachers."""

    patch: int = field(16, min=1, doc="token size in pixels (128 px -> 8 x 8 tokens)")
    query_stride: int = field(4, min=1, doc="pixels between query points; must divide patch")
    freqs: tuple[float, ...] = field([3.0, 10.0], doc="Fourier frequencies (rad per scene unit)")
    smoothness: float = field(1e-3, min=0.0, doc="second-difference penalty of the spline fit")

    def check(self, where: str) -> None:
        if self.patch % self.query_stride:
            raise ConfigError(f"{where}.query_stride: {self.query_stride} must divide patch {self.patch}")
        if not self.freqs:
            raise ConfigError(f"{where}.freqs: needs at least one frequency")


class FieldTeacher(Teacher):
    """A teacher whose features come from a trajectory field of the clip."""

    Config = FieldConfig
    exact_static = True

    def grid(self, height: int, width: int) -> tuple[int, int]:
        p = self.config.patch
        if height % p or width % p:
            raise Wam4dError(f"teacher {self.name}: frames {height}x{width} are not a multiple of "
                             f"patch {p}; set extract.teacher_args.patch to a divisor of both")
        return height // p, width // p

    def feature_dims(self) -> dict[str, int]:
        return {"trajectory": 24 * len(self.config.freqs) + EXTRA_DIMS}

    def field(self, clip: Clip) -> TrajectoryField:
        """The clip's trajectory field (implemented by each teacher)."""
        raise NotImplementedError

    def encode(self, clip: Clip) -> dict[str, np.ndarray]:
        h, w = clip.frames.shape[1:3]
        self.grid(h, w)
        fld = self.field(clip)
        return {"trajectory": token_features(fld, self.config.patch, self.config.freqs)}
