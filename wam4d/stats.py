"""Statistics of an experiment: rates with intervals, paired differences, a clear verdict.

Design of a comparison (``wam4d compare``): every arm is trained with the same
training seeds and evaluated on the same evaluation seeds (episode k of task t
starts from the same simulator state for every arm and every training seed).
Outcomes of an arm are therefore an array ``y[S, E]`` (training seeds x
evaluation episodes, episodes grouped by task), and the effect of an arm
against the control is the mean of the *paired* differences
``d[s, e] = y_arm[s, e] - y_control[s, e]``.

The primary interval (:func:`seed_t`) is Student t over the S seed-level
differences ``mean_e d[s, e]``, with S - 1 degrees of freedom. A seed's mean
difference carries both noises, its training seed's and its episodes', so the
sample variance of the S means estimates the variance of the estimate with no
variance component to model; the t quantile pays for estimating it from S
values. The p-value, Holm's adjustment, the verdict and the smallest difference
detected at 80 % power (noncentral t, :func:`detectable_from_interval`) all come
from this interval. It is for the study's evaluation episodes (the same scenes
for every arm). An arm x scene interaction, which would widen it for other
scenes, added 0-10 % (median 0) to the variance in the 36 contrasts of
results/metaworld_cpu_v2 (two-way ANOVA of the paired differences).

The crossed bootstrap (:func:`paired_bootstrap`: seeds and episodes resampled)
is kept as a secondary figure only: with S seeds it resamples S values, which
shrinks the seed variance by (S - 1) / S, and its percentiles act as a normal
quantile where t(S - 1) applies. With a seed SD of 15 points it covered 84 %
(3 seeds) and 89 % (5 seeds) instead of 95 % (the simulation in
tests/test_compare_stats.py).

Per-run summary metrics (probe accuracy, one number per training seed) use the
same t interval over seeds (:func:`paired_t`). :func:`variance_components` and
:func:`seeds_needed` size a design from a finished one (``--power-from``).

The t, noncentral t and chi-square distributions and the Wilson score interval
come from ``scipy.stats``; the crossed bootstrap and Holm's adjustment, which
scipy lacks, are implemented here.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy import stats as sps
from scipy.integrate import quad
from scipy.optimize import brentq

CONFIDENCE = 0.95
POWER = 0.8


@dataclass(frozen=True)
class Difference:
    """A paired difference (arm - control) with its interval and verdict."""

    mean: float
    lo: float
    hi: float
    p: float            # two-sided p-value (t, or bootstrap for the secondary figure); nan if none
    n_seeds: int
    n_units: int        # paired episodes per seed (success, video) or seeds (per-run metrics)
    method: str
    df: float = float("nan")  # degrees of freedom of the t interval (nan: not a t interval)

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


def paired_matrix(arm: np.ndarray, control: np.ndarray) -> np.ndarray:
    """``arm - control`` as [seeds, episodes] (a single row when given [E]); shapes must agree."""
    a, c = np.asarray(arm, np.float64), np.asarray(control, np.float64)
    if a.ndim == 1:
        a, c = a[None], c[None]
    if a.shape != c.shape or a.ndim != 2:
        raise ValueError(f"arm {a.shape} and control {c.shape} must both be [seeds, episodes]")
    return a - c


def _strata_index(strata: np.ndarray) -> list[np.ndarray]:
    return [np.flatnonzero(strata == g) for g in np.unique(strata)]


def paired_bootstrap(arm: np.ndarray, control: np.ndarray, strata: np.ndarray | None = None, *,
                     n_boot: int = 4000, seed: int = 0,
                     confidence: float = CONFIDENCE) -> Difference:
    """Mean paired difference of ``arm`` and ``control`` (both [S, E], NaN = missing) with a
    crossed bootstrap interval over training seeds (rows) and episodes (columns, resampled
    within ``strata`` [E], e.g. the task of each episode)."""
    d = paired_matrix(arm, control)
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


def _one_sample_t(d: np.ndarray, units: int, method: str,
                  confidence: float = CONFIDENCE) -> Difference:
    """Mean of per-seed differences ``d`` [S] with its t interval (S - 1 df)."""
    d = d[np.isfinite(d)]
    n = len(d)
    nan = float("nan")
    if n == 0:
        return Difference(nan, nan, nan, nan, 0, units, method)
    mean = float(d.mean())
    if n < 2:
        return Difference(mean, nan, nan, nan, 1, units, f"{method} (one seed: no interval)")
    se = float(d.std(ddof=1)) / math.sqrt(n)
    if se == 0:
        return Difference(mean, mean, mean, 1.0 if mean == 0 else 0.0, n, units, method, n - 1)
    res = sps.ttest_1samp(d, 0.0)
    ci = res.confidence_interval(confidence_level=confidence)
    return Difference(mean, float(ci.low), float(ci.high), float(res.pvalue), n, units, method, n - 1)


def paired_t(arm: np.ndarray, control: np.ndarray, confidence: float = CONFIDENCE) -> Difference:
    """Mean paired difference of per-seed values [S] with the t interval over seeds."""
    a, c = np.asarray(arm, np.float64), np.asarray(control, np.float64)
    if a.shape != c.shape or a.ndim != 1:
        raise ValueError(f"need per-seed values of equal length, got {a.shape} and {c.shape}")
    n = int(np.isfinite(a - c).sum())
    return _one_sample_t(a - c, n, "paired t over seeds", confidence)


def seed_means(arm: np.ndarray, control: np.ndarray) -> np.ndarray:
    """Per-seed mean paired difference [S] of ``arm`` and ``control`` [S, E] (NaN = missing;
    a seed with no paired episode gives NaN)."""
    d = paired_matrix(arm, control)
    ok = np.isfinite(d)
    with np.errstate(invalid="ignore"):
        return np.where(ok, d, 0.0).sum(axis=1) / ok.sum(axis=1)


def seed_t(arm: np.ndarray, control: np.ndarray, confidence: float = CONFIDENCE) -> Difference:
    """The primary interval: t over the seed-level mean paired differences, S - 1 df.

    ``arm`` and ``control`` are [S, E] outcomes on the same episodes (NaN = missing).
    """
    a = np.asarray(arm, np.float64)
    units = a.shape[-1] if a.ndim else 0
    return _one_sample_t(seed_means(arm, control), units, "paired t over seed means", confidence)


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


def _critical(df: float, confidence: float = CONFIDENCE) -> float:
    """Two-sided critical value: t with ``df`` degrees of freedom (normal when df is not finite)."""
    q = 1 - (1 - confidence) / 2
    return float(sps.t.ppf(q, df)) if np.isfinite(df) else float(sps.norm.ppf(q))


def t_power(effect: float, se: float, df: float, confidence: float = CONFIDENCE) -> float:
    """Power of the two-sided t test (``df`` degrees of freedom) against a true ``effect``
    whose estimate has standard error ``se`` (noncentral t; normal when df is not finite)."""
    if not se > 0:
        return float("nan")
    c, ncp = _critical(df, confidence), abs(effect) / se
    if not np.isfinite(df):
        return float(sps.norm.sf(c - ncp) + sps.norm.cdf(-c - ncp))
    p = float(sps.nct.sf(c, df, ncp) + sps.nct.cdf(-c, df, ncp))
    return p if np.isfinite(p) else _t_power_quad(c, df, ncp)  # scipy's nct: nan far in its tail


def _t_power_quad(c: float, df: float, ncp: float) -> float:
    """P(|T'| > c) for T' = (Z + ncp) / sqrt(W / df), W ~ chi2(df), by quadrature over W."""
    def given(w: float) -> float:
        r = c * math.sqrt(w / df)
        return float(sps.chi2.pdf(w, df) * (sps.norm.sf(r - ncp) + sps.norm.cdf(-r - ncp)))

    return float(min(1.0, quad(given, 0, np.inf, limit=200)[0]))


def detectable(se: float, df: float, power: float = POWER, confidence: float = CONFIDENCE) -> float:
    """Smallest true difference the two-sided t test detects with ``power``, given the
    estimate's standard error ``se`` and the interval's degrees of freedom."""
    if not (np.isfinite(se) and se > 0):
        return float("nan")
    hi = (_critical(df, confidence) + 4.0) * se
    while t_power(hi, se, df, confidence) < power:
        hi *= 2
    return float(brentq(lambda x: t_power(x, se, df, confidence) - power, 0.0, hi, xtol=1e-9 * se))


def detectable_from_interval(lo: float, hi: float, df: float = float("inf"),
                             power: float = POWER, confidence: float = CONFIDENCE) -> float:
    """Smallest true difference a design with this interval detects at 80 % power.

    The interval's half-width is ``t_crit(df)`` standard errors; detection uses the same t
    test (noncentral t). At 4 df that is ≈ 3.8 standard errors against the normal 2.8.
    Unlike :func:`minimal_detectable`, it carries every variance the interval does.
    """
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return float("nan")
    return detectable((hi - lo) / (2 * _critical(df, confidence)), df, power, confidence)


def sd_interval(sd: float, df: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Interval of a standard deviation estimated with ``df`` degrees of freedom (chi-square)."""
    if df < 1 or not np.isfinite(sd):
        return float("nan"), float("nan")
    tail = (1 - confidence) / 2
    return (float(sd * math.sqrt(df / sps.chi2.ppf(1 - tail, df))),
            float(sd * math.sqrt(df / sps.chi2.ppf(tail, df))))


@dataclass(frozen=True)
class Components:
    """Variance of a paired difference [S, E], split into its training-seed and episode parts."""

    n_seeds: int
    n_units: int          # paired episodes per seed
    mean: float
    seed_mean_sd: float   # SD of the S seed-level mean differences (what the t interval uses)
    episode_sd: float     # SD of one episode's difference within a seed (pooled over seeds)
    seed_sd: float        # SD of the seed term alone: sqrt(max(0, seed_mean_sd² - episode_sd² / E))

    def seed_mean_var(self, units: int) -> float:
        """Variance of one seed's mean difference over ``units`` paired episodes."""
        return self.seed_sd ** 2 + self.episode_sd ** 2 / units


def variance_components(arm: np.ndarray, control: np.ndarray) -> Components:
    """Seed and episode variance components of the paired difference (one-way, seeds random)."""
    m = seed_means(arm, control)
    d = paired_matrix(arm, control)
    ok = np.isfinite(d) & np.isfinite(m)[:, None]
    n_s = int(np.isfinite(m).sum())
    units = ok.sum(axis=1)
    resid = np.where(ok, d - np.where(np.isfinite(m), m, 0.0)[:, None], 0.0)
    within_df = int(units.sum() - n_s)
    ep_var = float((resid ** 2).sum() / within_df) if within_df > 0 else float("nan")
    fin = m[np.isfinite(m)]
    sm_sd = float(fin.std(ddof=1)) if n_s > 1 else float("nan")
    e = int(round(float(units[units > 0].mean()))) if n_s else 0
    seed_var = max(0.0, sm_sd ** 2 - ep_var / e) if n_s > 1 and e else float("nan")
    return Components(n_s, e, float(fin.mean()) if n_s else float("nan"), sm_sd,
                      math.sqrt(ep_var) if np.isfinite(ep_var) else float("nan"), math.sqrt(seed_var)
                      if np.isfinite(seed_var) else float("nan"))


def seeds_needed(effect: float, seed_mean_var: float, power: float = POWER,
                 confidence: float = CONFIDENCE, limit: int = 100_000) -> int:
    """Fewest seeds (>= 2) for the paired t test over seed means (n - 1 df) to detect ``effect``
    with ``power``, when one seed's mean difference has variance ``seed_mean_var``;
    ``limit`` + 1 when even ``limit`` seeds do not."""
    if not seed_mean_var > 0:
        return 2

    def ok(n: int) -> bool:
        return t_power(effect, math.sqrt(seed_mean_var / n), n - 1, confidence) >= power

    lo, hi = 2, 2
    while not ok(hi):
        if hi > limit:
            return limit + 1
        lo, hi = hi, 2 * hi
    while lo < hi:  # power rises with n: the first n that reaches it
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if ok(mid) else (mid + 1, hi)
    return hi


def mean_sd(values: list[float] | np.ndarray) -> tuple[float, float]:
    """Mean and sample standard deviation of finite values (sd nan for fewer than two)."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if not len(v):
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else float("nan")


__all__ = ["CONFIDENCE", "POWER", "Components", "Difference", "detectable", "detectable_from_interval",
           "holm", "mean_sd", "minimal_detectable", "paired_bootstrap", "paired_t", "rate_interval",
           "sd_interval", "seed_means", "seed_t", "seeds_needed", "t_cdf", "t_power", "t_quantile",
           "variance_components"]
