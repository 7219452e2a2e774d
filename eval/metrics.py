"""Evaluation metrics: success intervals, progress score, image quality.

Progress score (per episode, in [0, 1]) — the fraction of five sub-goals reached,
read from Meta-World's per-step ``info``:

1. ``contact``: ``info["near_object"]`` fired (hand within reach of the object);
2. ``quarter``: ``info["obj_to_target"]`` fell to <= 75 % of its first value;
3. ``half``: ... to <= 50 %;
4. ``three_quarters``: ... to <= 25 %;
5. ``success``: ``info["success"]`` fired.

Success counts every earlier sub-goal as reached: they are prerequisites, and
Meta-World's ``near_object`` does not fire on every task's successful path
(e.g. button-press). ``obj_to_target`` is the task's own distance between the
manipulated thing (or the hand, for reach) and its target.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wam4d.stats import rate_interval

SUBGOALS = ("contact", "quarter", "half", "three_quarters", "success")
_FRACTIONS = {"quarter": 0.75, "half": 0.5, "three_quarters": 0.25}


@dataclass
class ProgressTracker:
    """Accumulates the sub-goals of one episode from Meta-World's step infos."""

    first_distance: float | None = None
    reached: dict[str, int] = field(default_factory=dict)  # sub-goal -> first step reached
    steps: int = 0

    def update(self, info: dict[str, Any]) -> None:
        step = self.steps
        self.steps += 1
        dist = info.get("obj_to_target")
        if dist is not None:
            dist = float(dist)
            if self.first_distance is None:
                self.first_distance = dist
            for name, frac in _FRACTIONS.items():
                if name not in self.reached and self.first_distance > 1e-9 and dist <= frac * self.first_distance:
                    self.reached[name] = step
        if float(info.get("near_object", 0.0)) >= 1.0:
            self.reached.setdefault("contact", step)
        if float(info.get("success", 0.0)) >= 1.0:
            self.reached.setdefault("success", step)
            for name in SUBGOALS:
                self.reached.setdefault(name, step)

    @property
    def success(self) -> bool:
        return "success" in self.reached

    @property
    def score(self) -> float:
        return sum(name in self.reached for name in SUBGOALS) / len(SUBGOALS)


def summarize(episodes: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """Success rate with its 95 % Wilson interval (:func:`wam4d.stats.rate_interval`, the one
    `wam4d compare` reports), progress and length over episode records."""
    eps = list(episodes)
    n = len(eps)
    k = sum(bool(e["success"]) for e in eps)
    lo, hi = rate_interval(k, n)
    return {
        "episodes": n, "successes": k, "success_rate": k / n if n else float("nan"),
        "ci95": [lo, hi],
        "progress": float(np.mean([e["progress"] for e in eps])) if n else float("nan"),
        "mean_length": float(np.mean([e["length"] for e in eps])) if n else float("nan"),
        "subgoal_rates": {g: float(np.mean([g in e.get("subgoals", {}) for e in eps])) if n else float("nan")
                          for g in SUBGOALS},
    }


# -- image quality ---------------------------------------------------------------

PSNR_CAP_DB = 100.0  # value used in averages for a pair with zero error


def psnr(a: np.ndarray, b: np.ndarray, data_range: float = 255.0) -> float:
    """Peak signal-to-noise ratio in dB; ``inf`` for identical images."""
    a64, b64 = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a64.shape != b64.shape:
        raise ValueError(f"psnr: shapes differ {a64.shape} vs {b64.shape}")
    mse = float(np.mean((a64 - b64) ** 2))
    if mse == 0.0:
        return math.inf
    return 10.0 * math.log10(data_range * data_range / mse)


SSIM_SIGMA = 1.5  # Gaussian window of Wang et al. (2004)
SSIM_TRUNCATE = 3.5  # window radius int(3.5 * 1.5 + 0.5) = 5: the 11 x 11 window


def ssim(a: np.ndarray, b: np.ndarray, data_range: float = 255.0) -> float:
    """Mean structural similarity (Wang et al. 2004) of two [H, W] or [H, W, C] images; 1 for
    identical images.

    The same number as scikit-image's ``skimage.metrics.structural_similarity(a, b,
    gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=data_range,
    channel_axis=-1)`` (its documented settings to match Wang et al.): local means, variances
    and covariance weighted by a Gaussian of sigma 1.5 truncated at 3.5 sigma (11 x 11,
    reflected edges), population (not sample) statistics, K1 = 0.01, K2 = 0.03; the SSIM map
    is averaged over the pixels at least 5 from the border (where the window lies inside the
    image), then over channels. numpy and scipy only; tests compare with scikit-image.
    """
    from scipy.ndimage import gaussian_filter

    a64, b64 = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a64.shape != b64.shape:
        raise ValueError(f"ssim: shapes differ {a64.shape} vs {b64.shape}")
    if a64.ndim == 2:
        a64, b64 = a64[..., None], b64[..., None]
    if a64.ndim != 3:
        raise ValueError(f"ssim: expected [H, W] or [H, W, C] images, got shape {a64.shape}")
    pad = int(SSIM_TRUNCATE * SSIM_SIGMA + 0.5)
    if min(a64.shape[:2]) < 2 * pad + 1:
        raise ValueError(f"ssim: images of {a64.shape[0]} x {a64.shape[1]} px are smaller than "
                         f"the {2 * pad + 1} x {2 * pad + 1} window")

    def blur(img: np.ndarray) -> np.ndarray:  # per channel: no smoothing across the last axis
        return gaussian_filter(img, (SSIM_SIGMA, SSIM_SIGMA, 0.0), mode="reflect",
                               truncate=SSIM_TRUNCATE)

    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    mx, my = blur(a64), blur(b64)
    vx, vy, vxy = blur(a64 * a64) - mx * mx, blur(b64 * b64) - my * my, blur(a64 * b64) - mx * my
    s = ((2 * mx * my + c1) * (2 * vxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return float(s[pad:-pad, pad:-pad].mean(axis=(0, 1)).mean())


def mean_psnr(values: Iterable[float]) -> float:
    """Average of PSNR values with exact matches counted as :data:`PSNR_CAP_DB`."""
    vals = [min(v, PSNR_CAP_DB) for v in values]
    return float(np.mean(vals)) if vals else float("nan")
