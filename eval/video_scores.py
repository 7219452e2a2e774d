"""Scores of predicted frames against the frames observed, beside the trivial predictors.

PSNR / SSIM per horizon of one episode's predictions (:func:`score_predictions`),
pooled over episodes pair-weighted (:func:`aggregate`), with the same scores of
*copy the current frame* and *the training mean frame* on the same pairs.
Used by the closed-loop rollouts (:mod:`wam4d.eval.rollout`) and the video
prediction analysis (:mod:`wam4d.eval.videopred`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from wam4d.eval.metrics import PSNR_CAP_DB, psnr, ssim

# The predictors every model row is shown beside, as (key, label).
BASELINES = (("copy", "copy current frame"), ("mean", "training mean frame"))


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
        from wam4d.eval.report import image_grid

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


def _pooled(scores: list[dict[str, Any]], prefix: str) -> dict[str, Any]:
    """Pair-weighted PSNR / SSIM per horizon and overall of one predictor."""
    h = max((len(s["pairs"]) for s in scores), default=0)
    pairs = [sum(s["pairs"][k] for s in scores if k < len(s["pairs"])) for k in range(h)]
    ps = [sum(s[f"{prefix}psnr_sum"][k] for s in scores if k < len(s["pairs"])) for k in range(h)]
    ss = [sum(s[f"{prefix}ssim_sum"][k] for s in scores if k < len(s["pairs"])) for k in range(h)]
    total = sum(pairs)
    return {"pairs": pairs,
            "psnr_by_horizon": [p / n if n else float("nan") for p, n in zip(ps, pairs, strict=True)],
            "ssim_by_horizon": [s / n if n else float("nan") for s, n in zip(ss, pairs, strict=True)],
            "psnr": sum(ps) / total if total else float("nan"),
            "ssim": sum(ss) / total if total else float("nan")}


def aggregate(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """Pair-weighted mean PSNR / SSIM per horizon and overall over episode scores, with the
    baselines on the same pairs under ``baselines`` and the model's margin over copying
    the current frame per horizon (``margin_vs_copy_db``)."""
    scores = [e["videopred"] for e in episodes if e.get("videopred")]
    out = _pooled(scores, "")
    out["baselines"] = {key: _pooled(scores, f"{key}_") for key, _ in BASELINES
                        if scores and all(f"{key}_psnr_sum" in s for s in scores)}
    copy = out["baselines"].get("copy")
    if copy:
        out["margin_vs_copy_db"] = [m - c for m, c in zip(out["psnr_by_horizon"],
                                                          copy["psnr_by_horizon"], strict=True)]
    return out
