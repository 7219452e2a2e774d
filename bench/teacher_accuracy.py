"""Accuracy of a trajectory field against a reference (the oracle), and a static baseline.

Errors are measured over every (query frame, query point, clip frame) sample
where both fields have a trajectory: 3D end-point error is the distance
between the two trajectories' positions in the reference's scene units
(its first-frame camera coordinates divided by its scene scale), 2D track
error the pixel distance between their image tracks where the reference
point is visible. "Moving" samples are those of points whose reference
trajectory leaves its query-time position by more than ``moving_threshold``
scene units at some frame of the clip.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from wam4d.extract import bspline
from wam4d.extract.fields import TrajectoryField


def static_field(ref: TrajectoryField) -> TrajectoryField:
    """The trivial baseline: every point stays where it is seen, in 3D and in the image."""
    n = ref.num_frames
    pos = ref.positions()  # [F(s), Q, F(t), 3]
    here = pos[np.arange(n), :, np.arange(n)]  # [F(s), Q, 3] position at the query frame
    control = np.repeat(here[:, :, None, :], bspline.NUM_CONTROL, axis=2)
    tracks = np.broadcast_to(ref.query_uv[None, :, None, :].astype(np.float32), ref.tracks_uv.shape)
    return dataclasses.replace(ref, control=control.astype(np.float32), tracks_uv=tracks.copy())


def _stats(err: np.ndarray) -> dict[str, float]:
    if err.size == 0:
        return {"median": float("nan"), "p90": float("nan"), "count": 0}
    return {"median": float(np.median(err)), "p90": float(np.percentile(err, 90)), "count": int(err.size)}


def sample_errors(est: TrajectoryField, ref: TrajectoryField, moving_threshold: float = 0.01
                  ) -> dict[str, np.ndarray]:
    """Every sample's error: ``epe3d_{all,moving}`` (scene units; metric fields only) and
    ``track2d_{all,moving}`` (px), flattened."""
    if est.control.shape != ref.control.shape:
        raise ValueError(f"fields differ in shape: {est.control.shape} vs {ref.control.shape}")
    n = ref.num_frames
    p_ref = ref.positions()
    here = p_ref[np.arange(n), :, np.arange(n)]  # [F(s), Q, 3]
    moving = np.linalg.norm(p_ref - here[:, :, None], axis=-1).max(-1) > moving_threshold  # [F(s), Q]
    both = est.valid & ref.valid
    err2d = np.linalg.norm(est.tracks_uv - ref.tracks_uv, axis=-1)  # [F(s), Q, F(t)]
    vis = ref.visible & both[..., None]
    out = {"moving_fraction": np.array([moving[both].mean() if both.any() else 0.0])}
    for name, sel in (("all", both), ("moving", both & moving)):
        if est.metric and ref.metric:
            err3d = np.linalg.norm(est.positions() * (est.scale / ref.scale) - p_ref, axis=-1)
            out[f"epe3d_{name}"] = err3d[sel].ravel()
        out[f"track2d_{name}"] = err2d[vis & sel[..., None]].ravel()
    return out


def compare(est: TrajectoryField, ref: TrajectoryField, moving_threshold: float = 0.01) -> dict:
    """Median / p90 of the 3D end-point and 2D track errors of ``est`` against ``ref``."""
    errs = sample_errors(est, ref, moving_threshold)
    out: dict = {"moving_fraction": float(errs.pop("moving_fraction")[0])}
    out.update({k: _stats(v) for k, v in errs.items()})
    return out
