"""Scores of one episode's predicted frames against the frames observed.

PSNR / SSIM sums per horizon (:func:`score_predictions`) with the same sums of
*copy the current frame* and *the training mean frame* on the same pairs, written
into each rollout record while its frames are at hand; the video prediction
analysis (:mod:`wam4d.analysis.videopred`) pools them over episodes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from wam4d.eval.metrics import PSNR_CAP_DB, psnr, ssim


def score_predictions(frames: list[np.ndarray], predictions: list[tuple[int, np.ndarray]], policy: Any,
                      *, out_dir: str = "", name: str = "") -> dict[str, Any]:
    """PSNR / SSIM per horizon of one episode's predictions and of the baselines on the same
    pairs (``copy_*``: the frame at the decision step; ``mean_*``: the training mean frame,
    when the checkpoint has one); a picture if ``out_dir``."""
    stride = int(policy.frame_stride)
    horizons = max((len(p) for _, p in predictions), default=0)
    mean_frame = getattr(policy, "mean_frame", None)
    keys = ["", "copy_"] + (["mean_"] if mean_frame is not None else [])
    ps = {k: [[] for _ in range(horizons)] for k in keys}
    ss = {k: [[] for _ in range(horizons)] for k in keys}
    shown: list[tuple[int, np.ndarray]] = []  # predictions whose every target was observed
    for step, pred in predictions:
        targets = [step + (k + 1) * stride for k in range(len(pred))]
        now = policy.resize(frames[step])
        for k, j in enumerate(targets):
            if j >= len(frames):
                break
            gt = policy.resize(frames[j])
            for key, guess in (("", pred[k]), ("copy_", now), ("mean_", mean_frame)):
                if key in ps:
                    ps[key][k].append(min(psnr(guess, gt), PSNR_CAP_DB))
                    ss[key][k].append(ssim(guess, gt))
        if targets and targets[-1] < len(frames):
            shown.append((step, pred))
    if out_dir and name and shown:
        from wam4d.figures import image_grid

        step, pred = shown[len(shown) // 2]
        now = policy.resize(frames[step])
        gts = [policy.resize(frames[step + (k + 1) * stride]) for k in range(len(pred))]
        image_grid([[now, *pred], [now, *gts]], ["predicted", "observed"],
                   ["now"] + [f"+{(k + 1) * stride}" for k in range(len(pred))],
                   Path(out_dir) / "pictures" / f"{name}.png", title=f"{name}, step {step}")
    out: dict[str, Any] = {"pairs": [len(v) for v in ps[""]]}
    for key in keys:
        out[f"{key}psnr_sum"] = [float(np.sum(v)) for v in ps[key]]
        out[f"{key}ssim_sum"] = [float(np.sum(v)) for v in ss[key]]
    return out
