"""Statistics of an experiment: rates with intervals, paired differences, a clear verdict.

Design of a comparison (``wam4d compare``): every arm is trained with the same
training seeds and evaluated on the same evaluation seeds (episode k of task t
starts from the same simulator state for every arm and every training seed).
Outcomes of an arm are therefore an array ``y[S, E]`` (training seeds x
evaluation episodes, episodes grouped by task), and the effect of an arm
against the control is the mean of the *paired* differences
``d[s, e] = y_arm[s, e] - y_control[s, e]``.

Its interval comes from a crossed bootstrap: one replicate draws S training
seeds with replacement and, independently, E episodes with replacement within
each task (so every task keeps its weight); the statistic is the mean of ``d``
over the drawn seeds x drawn episodes. Both sources of noise, the training
seed and the evaluation episode, are resampled. With very few training
seeds (S = 3 gives only 10 distinct seed draws) the seed part is coarse; the
report says so.

A difference is *distinguishable from zero* when its 95 % interval excludes
zero; because a report makes many comparisons, the Holm-adjusted verdict over
the comparisons of one table is given too.

Per-run summary metrics (probe accuracy, one number per training seed) are
compared with the paired t interval over training seeds.

The Student t distribution, the paired t interval and the Wilson score interval
come from ``scipy.stats`` (exact to machine precision and fast); the crossed
bootstrap and Holm's adjustment, which scipy lacks, are implemented here.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy import stats as sps

CONFIDENCE = 0.95


@dataclass(frozen=True)
class Difference:
    """A paired difference (arm - control) with its interval and verdict."""

    mean: float
    lo: float
    hi: float
    p: float            # two-sided p-value (bootstrap or t); nan when not computable
    n_seeds: int
    n_units: int        # paired episodes per seed (bootstrap) or seeds (t)
    method: str

    @property
    def distinguishable(self) -> bool:
        return bool(np.isfinite(self.lo) and np.isfinite(self.hi) and (self.lo > 0 or self.hi < 0))

    def verdict(self) -> str:
        if not np.isfinite(self.mean):
            return "no data"
        if not self.distinguishable:
            return "not distinguishable from 0"
        return "higher" if self.mean > 0 else "lower"

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "distinguishable": self.distinguishable, "verdict": self.verdict()}


def rate_interval(successes: int, n: int) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate (episodes treated as independent);
    (0, 1) when there are no episodes."""
    k, n = int(successes), int(n)
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= k <= n:
        raise ValueError(f"successes {k} outside [0, {n}]")
    ci = sps.binomtest(k, n).proportion_ci(confidence_level=CONFIDENCE, method="wilson")
    return (0.0 if k == 0 else float(ci.low)), (1.0 if k == n else float(ci.high))


def _strata_index(strata: np.ndarray) -> list[np.ndarray]:
    return [np.flatnonzero(strata == g) for g in np.unique(strata)]


def paired_bootstrap(arm: np.ndarray, control: np.ndarray, strata: np.ndarray | None = None, *,
                     n_boot: int = 4000, seed: int = 0,
                     confidence: float = CONFIDENCE) -> Difference:
    """Mean paired difference of ``arm`` and ``control`` (both [S, E], NaN = missing) with a
    crossed bootstrap interval over training seeds (rows) and episodes (columns, resampled
    within ``strata`` [E], e.g. the task of each episode)."""
    a, c = np.asarray(arm, np.float64), np.asarray(control, np.float64)
    if a.ndim == 1:
        a, c = a[None], c[None]
    if a.shape != c.shape or a.ndim != 2:
        raise ValueError(f"arm {a.shape} and control {c.shape} must both be [seeds, episodes]")
    d = a - c
    s, e = d.shape
    strata = np.zeros(e, np.int64) if strata is None else np.asarray(strata)
    if strata.shape != (e,):
        raise ValueError(f"strata must have one entry per episode ({e}), got {strata.shape}")
    valid = np.isfinite(d)
    if not valid.any():
        nan = float("nan")
        return Difference(nan, nan, nan, nan, s, e, "bootstrap")
    mean = float(d[valid].mean())
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, s, size=(n_boot, s))
    cols = np.concatenate([idx[rng.integers(0, len(idx), size=(n_boot, len(idx)))]
                           for idx in _strata_index(strata)], axis=1)
    boot = np.empty(n_boot)
    for start in range(0, n_boot, 256):  # chunks keep the [B, S, E] gather small
        r, k = rows[start:start + 256], cols[start:start + 256]
        block = d[r[:, :, None], k[:, None, :]]
        with warnings.catch_warnings():  # a draw of only missing episodes gives nan, dropped below
            warnings.simplefilter("ignore", RuntimeWarning)
            boot[start:start + 256] = np.nanmean(block.reshape(len(r), -1), axis=1)
    boot = boot[np.isfinite(boot)]
    tail = (1 - confidence) / 2
    lo, hi = np.quantile(boot, [tail, 1 - tail])
    p = min(1.0, 2 * min(np.mean(boot <= 0), np.mean(boot >= 0))) if np.ptp(boot) > 0 else (
        1.0 if mean == 0 else 0.0)
    return Difference(mean, float(lo), float(hi), float(p), s, e, "crossed bootstrap")


def t_cdf(x: float, df: int) -> float:
    """Student t distribution function with ``df`` degrees of freedom."""
    if df <= 0:
        raise ValueError(f"degrees of freedom must be positive, got {df}")
    return float(sps.t.cdf(x, df))


def t_quantile(q: float, df: int) -> float:
    """Inverse of :func:`t_cdf`: the ``q`` quantile of Student t with ``df`` degrees of freedom."""
    if not 0 < q < 1:
        raise ValueError(f"quantile level must be in (0, 1), got {q}")
    if df <= 0:
        raise ValueError(f"degrees of freedom must be positive, got {df}")
    return float(sps.t.ppf(q, df))


def paired_t(arm: np.ndarray, control: np.ndarray, confidence: float = CONFIDENCE) -> Difference:
    """Mean paired difference of per-seed values [S] with the t interval over seeds."""
    a, c = np.asarray(arm, np.float64), np.asarray(control, np.float64)
    if a.shape != c.shape or a.ndim != 1:
        raise ValueError(f"need per-seed values of equal length, got {a.shape} and {c.shape}")
    d = (a - c)[np.isfinite(a - c)]
    n = len(d)
    nan = float("nan")
    if n == 0:
        return Difference(nan, nan, nan, nan, 0, 0, "paired t")
    mean = float(d.mean())
    if n < 2:
        return Difference(mean, nan, nan, nan, 1, 1, "paired t (one seed: no interval)")
    se = float(d.std(ddof=1)) / math.sqrt(n)
    if se == 0:
        return Difference(mean, mean, mean, 1.0 if mean == 0 else 0.0, n, n, "paired t over seeds")
    res = sps.ttest_1samp(d, 0.0)  # the paired t test is the one-sample test of the differences
    ci = res.confidence_interval(confidence_level=confidence)
    return Difference(mean, float(ci.low), float(ci.high), float(res.pvalue), n, n,
                      "paired t over seeds")


def holm(pvalues: list[float], alpha: float = 1 - CONFIDENCE) -> list[bool]:
    """Holm's step-down rejections (True = distinguishable after adjustment); NaN never rejects."""
    order = sorted((p, i) for i, p in enumerate(pvalues) if np.isfinite(p))
    out = [False] * len(pvalues)
    m = len(order)
    for rank, (p, i) in enumerate(order):
        if p > alpha / (m - rank):
            break
        out[i] = True
    return out


def minimal_detectable(p: float, n_episodes: int, power_z: float = 0.8416,
                       z: float = 1.959963984540054) -> float:
    """Smallest true difference of two success rates near ``p`` that ``n_episodes`` paired
    episodes per arm detect with 80 % power at the 5 % level, assuming independent episodes
    (a rough guide: pairing lowers it, seed variance raises it)."""
    if n_episodes <= 0:
        return float("nan")
    p = min(max(p, 0.05), 0.95)
    return (z + power_z) * math.sqrt(2 * p * (1 - p) / n_episodes)


def detectable_from_interval(lo: float, hi: float, power_z: float = 0.8416,
                             z: float = 1.959963984540054) -> float:
    """Smallest true difference a design with this 95 % interval detects with 80 % power.

    The interval's half-width is ``z`` standard errors, and detection at 80 % power needs the
    effect ``z + power_z`` standard errors from zero (normal approximation). Unlike
    :func:`minimal_detectable`, it carries every variance the interval does: a crossed
    bootstrap's seed-to-seed spread as well as the episodes'.
    """
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return float("nan")
    return (z + power_z) * (hi - lo) / (2 * z)


def mean_sd(values: list[float] | np.ndarray) -> tuple[float, float]:
    """Mean and sample standard deviation of finite values (sd nan for fewer than two)."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if not len(v):
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else float("nan")


__all__ = ["CONFIDENCE", "Difference", "detectable_from_interval", "holm", "mean_sd",
           "minimal_detectable", "paired_bootstrap",
           "paired_t", "rate_interval", "t_cdf", "t_quantile"]
