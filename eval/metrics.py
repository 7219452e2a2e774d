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

SUBGOALS = ("contact", "quarter", "half", "three_quarters", "success")
_FRACTIONS = {"quarter": 0.75, "half": 0.5, "three_quarters": 0.25}
Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion (0, 1 for n == 0)."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"successes {successes} outside [0, {n}]")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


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
    """Success rate with Wilson interval, progress and length over episode records."""
    eps = list(episodes)
    n = len(eps)
    k = sum(bool(e["success"]) for e in eps)
    lo, hi = wilson_interval(k, n)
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


def ssim(a: np.ndarray, b: np.ndarray, data_range: float = 255.0) -> float:
    """Structural similarity (Wang et al. 2004): 11x11 Gaussian window, sigma 1.5,
    K1 = 0.01, K2 = 0.03, computed per channel and averaged; 1 for identical images."""
    import cv2

    a64, b64 = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a64.shape != b64.shape:
        raise ValueError(f"ssim: shapes differ {a64.shape} vs {b64.shape}")
    if a64.ndim == 2:
        a64, b64 = a64[..., None], b64[..., None]
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    values = []
    for ch in range(a64.shape[-1]):
        x, y = a64[..., ch], b64[..., ch]

        def blur(img: np.ndarray) -> np.ndarray:
            return cv2.GaussianBlur(img, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT)

        mx, my = blur(x), blur(y)
        sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
        num = (2 * mx * my + c1) * (2 * sxy + c2)
        den = (mx * mx + my * my + c1) * (sxx + syy + c2)
        values.append(float(np.mean(num / den)))
    return float(np.mean(values))


def mean_psnr(values: Iterable[float]) -> float:
    """Average of PSNR values with exact matches counted as :data:`PSNR_CAP_DB`."""
    vals = [min(v, PSNR_CAP_DB) for v in values]
    return float(np.mean(vals)) if vals else float("nan")


# -- distribution metrics (probes) -------------------------------------------------

def distribution_metrics(target: np.ndarray, pred_logits: np.ndarray,
                         ks: tuple[int, ...] = (1, 5, 10)) -> dict[str, float]:
    """Compare predicted score distributions with target distributions, row-wise.

    ``target`` [M, N] rows sum to 1; ``pred_logits`` [M, N]. Returns mean
    KL(target || pred), cross-entropy H(target, pred) in nats, Top-k (is the
    target's most likely candidate among the k highest predictions) and the mean
    1-based rank of that candidate in the prediction.
    """
    t = np.asarray(target, np.float64)
    z = np.asarray(pred_logits, np.float64)
    if t.shape != z.shape or t.ndim != 2:
        raise ValueError(f"target {t.shape} and predictions {z.shape} must both be [M, N]")
    z = z - z.max(axis=1, keepdims=True)
    logp = z - np.log(np.exp(z).sum(axis=1, keepdims=True))
    with np.errstate(divide="ignore", invalid="ignore"):
        tlogt = np.where(t > 0, t * np.log(np.where(t > 0, t, 1.0)), 0.0)
    ce = -(t * logp).sum(axis=1)
    kl = tlogt.sum(axis=1) + ce
    best = t.argmax(axis=1)
    best_score = z[np.arange(len(z)), best]
    rank = 1 + (z > best_score[:, None]).sum(axis=1)
    out = {"kl": float(kl.mean()), "ce": float(ce.mean()), "rank": float(rank.mean())}
    for k in ks:
        out[f"top{k}"] = float((rank <= k).mean())
    return out
