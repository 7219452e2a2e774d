"""Clamped cubic B-splines over clip time: the trajectory-field parameterisation.

A trajectory is ``X(t) = sum_k B_k(t) P_k`` for clip time ``t`` in [0, 1] with
``K = 10`` control points ``P_k`` and the clamped knot vector
``[0,0,0,0, 1/3,1/3,1/3, 2/3,2/3,2/3, 1,1,1,1]``: three cubic Bezier segments
joined with C0 continuity, so the curve passes through ``P0, P3, P6, P9`` at
``t = 0, 1/3, 2/3, 1``. Fitting is a (weighted) least-squares problem sharing
one basis matrix per clip; a small second-difference penalty on the control
points keeps segments without observations (occlusion, short clips) defined.
"""

from __future__ import annotations

import numpy as np

DEGREE = 3
KNOTS = np.array([0, 0, 0, 0, 1 / 3, 1 / 3, 1 / 3, 2 / 3, 2 / 3, 2 / 3, 1, 1, 1, 1], dtype=np.float64)
NUM_CONTROL = len(KNOTS) - DEGREE - 1  # 10
KNOT_TIMES = np.array([0.0, 1 / 3, 2 / 3, 1.0])  # where the curve interpolates P0, P3, P6, P9
KNOT_CONTROL = np.array([0, 3, 6, 9])


def basis(t: np.ndarray | float, knots: np.ndarray = KNOTS, degree: int = DEGREE) -> np.ndarray:
    """Basis matrix ``[T, K]`` of a clamped B-spline at times ``t`` (Cox-de Boor).

    The right end ``t = 1`` belongs to the last non-empty knot span, so the
    clamped curve ends exactly at its last control point.
    """
    t = np.atleast_1d(np.asarray(t, dtype=np.float64))
    if np.any(t < knots[0] - 1e-9) or np.any(t > knots[-1] + 1e-9):
        raise ValueError(f"spline time outside [{knots[0]}, {knots[-1]}]: {t.min()}..{t.max()}")
    t = np.clip(t, knots[0], knots[-1])
    n_spans = len(knots) - 1
    # degree-0 basis: indicator of the span [k_i, k_{i+1}); the last non-empty span is closed
    b = ((knots[None, :-1] <= t[:, None]) & (t[:, None] < knots[None, 1:])).astype(np.float64)
    last = max(i for i in range(n_spans) if knots[i] < knots[i + 1])
    b[t >= knots[-1], last] = 1.0
    for p in range(1, degree + 1):
        nb = np.zeros((len(t), n_spans - p))
        for i in range(n_spans - p):
            left_den = knots[i + p] - knots[i]
            right_den = knots[i + p + 1] - knots[i + 1]
            if left_den > 0:
                nb[:, i] += (t - knots[i]) / left_den * b[:, i]
            if right_den > 0:
                nb[:, i] += (knots[i + p + 1] - t) / right_den * b[:, i + 1]
        b = nb
    return b


def clip_times(num_frames: int) -> np.ndarray:
    """Clip-relative time of each frame: ``i / (F - 1)`` (a single frame sits at 0)."""
    if num_frames <= 1:
        return np.zeros(max(num_frames, 0))
    return np.arange(num_frames, dtype=np.float64) / (num_frames - 1)


def _second_difference(k: int) -> np.ndarray:
    d = np.zeros((k - 2, k))
    for i in range(k - 2):
        d[i, i:i + 3] = (1.0, -2.0, 1.0)
    return d


def fit(times: np.ndarray, points: np.ndarray, weights: np.ndarray | None = None, *,
        smoothness: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares control points of trajectories observed at ``times``.

    ``points`` is ``[..., T, C]`` (C coordinates, usually 3) and ``weights`` an
    optional ``[..., T]`` per-observation weight (0 = unobserved). Returns the
    control points ``[..., K, C]`` and a confidence ``[..., K]`` that is
    ``1 + sum_t w_t B_k(t)`` (so >= 1, larger where more observations support
    a control point). ``smoothness`` weighs a second-difference penalty on the
    control points; 0 gives the plain least-squares fit.
    """
    b = basis(times)  # [T, K]
    pts = np.asarray(points, dtype=np.float64)
    lead = pts.shape[:-2]
    t_len, c = pts.shape[-2:]
    if b.shape[0] != t_len:
        raise ValueError(f"{t_len} observations per trajectory but {b.shape[0]} times")
    pts = pts.reshape(-1, t_len, c)
    # the penalty, plus a tiny ridge that keeps fully unobserved trajectories solvable
    # (those are flagged invalid upstream)
    reg = smoothness * (_second_difference(NUM_CONTROL).T @ _second_difference(NUM_CONTROL))
    reg = reg + 1e-9 * np.eye(NUM_CONTROL)
    w = (np.ones(pts.shape[:2]) if weights is None
         else np.asarray(weights, dtype=np.float64).reshape(-1, t_len))
    ctrl = np.empty((pts.shape[0], NUM_CONTROL, c))
    full = np.all(w == 1.0, axis=1)  # fully observed: one shared solve (the common case)
    if full.any():
        ctrl[full] = np.linalg.solve(b.T @ b + reg, b.T) @ pts[full]
    part = ~full
    if part.any():
        bw = b.T[None] * w[part][:, None, :]  # [M, K, T]
        ctrl[part] = np.linalg.solve(bw @ b + reg, bw @ pts[part])
    conf = 1.0 + w @ b
    return ctrl.reshape(*lead, NUM_CONTROL, c), conf.reshape(*lead, NUM_CONTROL)


def evaluate(control: np.ndarray, times: np.ndarray | float) -> np.ndarray:
    """Positions ``[..., T, C]`` of trajectories ``[..., K, C]`` at ``times``."""
    return basis(times) @ control

