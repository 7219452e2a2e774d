"""The paper's claims, each checked against the finished runs of a comparison.

Every claim names the paper's numbers, the measured paired difference (with
its t interval over training seeds, S - 1 df) for each compared arm, and a
verdict from that interval alone:
*supports* (the interval excludes zero on the paper's side), *contradicts*
(it excludes zero on the other side) or *cannot resolve* (it contains zero;
the text then says whether an effect as large as the paper's is still inside
the interval or already excluded). An interval of no width (both arms at the
same floor or ceiling) is said to be one, not read as a precise zero. The
crossed bootstrap is shown beside it as a secondary figure and decides nothing.
Verdicts on a partial experiment are marked provisional.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from wam4d import stats
from wam4d.compare.data import AVERAGE, video_value

# The report's perturbed-average pseudo condition (see wam4d.compare.report).


@dataclass(frozen=True)
class Claim:
    key: str
    text: str
    paper: str
    effect: float | None     # the paper's effect in the measured unit (None: no paper number)
    kind: str                # success | probe | videopred | similarity
    condition: str = "clean"
    against: str = "control"  # control | random_control
    unit: str = "points"


CLAIMS = (
    Claim("in_distribution", "Alignment improves in-distribution success modestly",
          "LIBERO 98.2 → 98.6 % (+0.4 points)", 0.4, "success", "clean"),
    Claim("shift_average", "Alignment improves success strongly under distribution shift",
          "LIBERO-Plus average 62.2 → 71.0 % (+8.8 points)", 8.8, "success", AVERAGE),
    Claim("camera", "The largest gain is under camera perturbation",
          "LIBERO-Plus camera 27.9 → 45.2 % (+17.3 points)", 17.3, "success", "camera"),
    Claim("not_regularisation", "The gain needs the 4D teacher: aligning to a random target of the "
          "same shape does not give it", "not tested in the paper (control of this experiment)", None,
          "success", AVERAGE, "random_control"),
    Claim("probe_dest", "Destinations are easier to read from the aligned block",
          "destination Top-1 0.415 → 0.449 (LIBERO)", 0.034, "probe", "dest", unit="Top-1"),
    Claim("probe_f2f", "Frame-to-frame motion is easier to read from the aligned block",
          "frame-to-frame Top-1 0.404 → 0.420 (LIBERO)", 0.016, "probe", "f2f", unit="Top-1"),
    Claim("videopred", "Video prediction improves under perturbation",
          "PSNR 19.22 → 21.44 dB, SSIM 0.75 → 0.83 (LIBERO-Plus)", 2.22, "videopred", AVERAGE,
          unit="dB"),
    Claim("difference_similarity", "An unaligned WAM's frame-to-frame feature differences resemble "
          "the 4D teacher more than its features do", "Fig. 2 (RoboTwin; qualitative)", None,
          "similarity", unit="correlation"),
)


def _scale(claim: Claim) -> float:
    return 100.0 if claim.kind == "success" else 1.0


def _no_width(d: stats.Difference) -> bool:
    return bool(d.hi - d.lo <= 1e-12 * max(1.0, abs(d.mean)))


def verdict(d: stats.Difference | None, claim: Claim) -> str:
    """Verdict of one measured difference (effect in the claim's unit; positive = the paper's side)."""
    if d is None or not np.isfinite(d.mean):
        return "not measured yet"
    s = _scale(claim)
    if not (np.isfinite(d.lo) and np.isfinite(d.hi)):
        return f"cannot resolve: one seed gives no interval (Δ {s * d.mean:+.3g})"
    if _no_width(d):
        # Every seed gave the same difference: both arms sat at the same floor or ceiling on
        # every paired episode (or seed), so the interval measures nothing about an effect.
        return (f"cannot resolve: every seed gives Δ {s * d.mean:+.3g} {claim.unit} (the arms "
                "share a floor or ceiling; the interval has no width)")
    if d.lo > 0:
        text = "**supports**"
        if claim.effect is not None:
            text += f" the direction (Δ {s * d.mean:+.3g} vs the paper's {claim.effect:+.3g} {claim.unit})"
        return text
    if d.hi < 0:
        return f"**contradicts**: the interval lies below zero (Δ {s * d.mean:+.3g} {claim.unit})"
    text = f"cannot resolve: the interval [{s * d.lo:+.3g}, {s * d.hi:+.3g}] contains zero"
    if claim.effect is not None:
        if s * d.hi < claim.effect:
            text += f", and excludes an effect as large as the paper's ({claim.effect:+.3g} {claim.unit})"
        else:
            text += f"; the paper's effect ({claim.effect:+.3g} {claim.unit}) is inside it too"
    return text


def measure(a: Any, claim: Claim, arm: str) -> tuple[stats.Difference | None, str]:
    """The difference a claim is judged on for ``arm``, and the arm it is compared with."""
    exp = a.exp
    other = exp.control if claim.against == "control" else exp.roles.get("random_control", "")
    if not other or other == arm:
        return None, other
    if claim.kind == "success":
        if claim.condition not in ("clean", AVERAGE) and claim.condition not in exp.perturbations:
            return None, other
        if claim.condition == AVERAGE and not exp.perturbations:
            return None, other
        return a.difference(arm, other, claim.condition), other
    if claim.kind == "probe":
        return a.seed_difference("probe", arm, other,
                                 lambda r, k=claim.condition: r["probes"][k]["top1"]), other
    if claim.kind == "videopred":
        cond = AVERAGE if exp.perturbations else "clean"
        return a.difference(arm, other, cond, "videopred", video_value(a.res)), other
    return None, other


def _similarity_gap(a: Any) -> stats.Difference | None:
    """Control arm: mean over blocks of (difference - absolute) similarity, t over seeds vs 0."""
    arm = a.exp.control
    gaps = []
    for s in a.seeds(a.res.similarity, arm):
        layers = a.res.similarity[f"{arm}-s{s}"]["layers"]
        gaps.append(float(np.mean([v["difference"] - v["absolute"] for v in layers.values()])))
    if not gaps:
        return None
    g = np.array(gaps)
    return stats.paired_t(g, np.zeros_like(g))


def secondary(a: Any, claim: Claim, arm: str, other: str) -> stats.Difference | None:
    """The crossed bootstrap of a success or video claim's difference (shown, never decisive)."""
    exp = a.exp
    if claim.kind == "success" and (claim.condition in ("clean", AVERAGE)
                                    or claim.condition in exp.perturbations):
        if claim.condition == AVERAGE and not exp.perturbations:
            return None
        return a.bootstrap(arm, other, claim.condition)
    if claim.kind == "videopred":
        return a.bootstrap(arm, other, AVERAGE if exp.perturbations else "clean", "videopred",
                           video_value(a.res))
    return None


def _detectable(d: stats.Difference, claim: Claim) -> str:
    """What the design could have detected, from the measured interval (its variance and df)."""
    mde = _scale(claim) * stats.detectable_from_interval(d.lo, d.hi, d.df)
    if not np.isfinite(mde) or _no_width(d):  # no interval, or one that measures nothing
        return "no interval to size the design from"
    return f"smallest true difference detected at 80 % power ≈ {mde:.3g} {claim.unit}"


def _method(d: stats.Difference) -> str:
    """How the interval was made, with its df and unadjusted p-value where it has them."""
    if not np.isfinite(d.df):
        return d.method
    return f"{d.method} ({d.df:g} df, p = {d.p:.2g} unadjusted)"


def _why(a: Any, claim: Claim, d: stats.Difference | None) -> str:
    if d is None:
        return ""
    if claim.kind == "success":
        e = d.n_units
        base = [a.rate(a.exp.control, c)[0] / max(1, a.rate(a.exp.control, c)[1])
                for c in (["clean"] if claim.condition == "clean" else list(a.exp.perturbations))]
        mde = stats.minimal_detectable(float(np.mean(base)) if base else 0.5, e * d.n_seeds)
        half = (f"interval half-width {50 * (d.hi - d.lo):.1f} points; "
                if np.isfinite(d.hi - d.lo) else "")
        return (f"{d.n_seeds} seed(s) x {e} paired episodes; {_method(d)}; {half}"
                f"{_detectable(d, claim)}; independent episodes alone would detect ≈ "
                f"{100 * mde:.0f} points")
    text = f"{d.n_seeds} seed(s); {_method(d)}"
    text += f"; {_detectable(d, claim)}"
    if claim.kind == "probe":
        top = [r["probes"][claim.condition]["top1"] for r in a.res.probe.values()]
        if top and min(top) >= 0.95:
            text += "; the probe saturates (Top-1 ≥ 0.95 in every run): uninformative here"
    return text


def claims_section(a: Any, complete: bool) -> str:
    """Markdown: one row per claim and compared arm, with verdict and the reason."""
    from wam4d.figures import markdown_table

    exp = a.exp
    method = exp.roles.get("method", "")
    order = ([method] if method in a.others else []) + [x for x in a.others if x != method]
    rows = []
    for claim in CLAIMS:
        if claim.kind == "similarity":
            d = _similarity_gap(a)
            rows.append([claim.text, claim.paper, f"`{exp.control}` (difference − feature similarity)",
                         _cell(d, 1.0), verdict(d, claim), "", _why(a, claim, d)])
            continue
        arms = order if claim.against == "control" else [x for x in order if x != exp.roles.get(
            "random_control")]
        for arm in arms:
            d, other = measure(a, claim, arm)
            if not other or (d is None and claim.kind == "success" and claim.condition == "camera"
                             and "camera" not in exp.perturbations):
                continue
            rows.append([claim.text, claim.paper, f"`{arm}` − `{other}`", _cell(d, _scale(claim)),
                         verdict(d, claim), _cell(secondary(a, claim, arm, other), _scale(claim)),
                         _why(a, claim, d)])
    note = ("" if complete else "**Provisional**: the experiment is not finished; these verdicts use "
            "the finished runs only and may change.\n\n")
    return (note + "Verdicts come from the 95 % t intervals over training seeds alone (S − 1 degrees "
            "of freedom; the p-values, Holm's adjustment and the detectable differences use the same "
            "interval). The crossed bootstrap is shown for comparison only: at few seeds it is too "
            "narrow (it resamples only S seed values and uses no t quantile) and it decides nothing. "
            "`method` = the paper's form of 4D-WAM in this experiment"
            + (f" (`{method}`)" if method else "") + ".\n\n"
            + markdown_table(["claim", "paper", "comparison", "Δ [95 % CI]", "verdict",
                              "crossed bootstrap (secondary)", "why"], rows))


def _cell(d: stats.Difference | None, scale: float) -> str:
    if d is None or not np.isfinite(d.mean):
        return "–"
    if not (np.isfinite(d.lo) and np.isfinite(d.hi)):
        return f"{scale * d.mean:+.3g}"
    return f"{scale * d.mean:+.3g} [{scale * d.lo:+.3g}, {scale * d.hi:+.3g}]"


__all__ = ["CLAIMS", "Claim", "claims_section", "measure", "secondary", "verdict"]
