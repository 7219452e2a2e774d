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

Every claim names the benchmark its number comes from, and every result the
benchmark it is measured on (the experiment's simulator, clean or perturbed;
LIBERO-Plus = LIBERO under perturbation). A claim is checked directly only
against a result of its own benchmark. A result of another simulator stands in
only as a declared analogue (:data:`ANALOGUES`: Meta-World for LIBERO, perturbed
Meta-World for LIBERO-Plus), labelled *indirect* with a verdict that says so;
any other pairing is refused (:class:`CrossBenchmark`), not judged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from wam4d import stats
from wam4d.compare.data import AVERAGE, video_value
from wam4d.envs.simulators import BENCHMARKS, LABELS
from wam4d.errors import Wam4dError

# The benchmark of a result: (simulator, perturbed) -> its name in claims.
RESULT_BENCHMARKS = {("metaworld", False): "Meta-World", ("metaworld", True): "Meta-World perturbations",
                     ("libero", False): "LIBERO", ("libero", True): "LIBERO-Plus"}
# Results that may stand in for a claim's benchmark, as an indirect comparison (an analogue):
# the same kind of condition (clean / perturbed) on another simulator.
ANALOGUES = {"LIBERO": ("Meta-World",), "LIBERO-Plus": ("Meta-World perturbations",),
             "RoboTwin": ("Meta-World", "LIBERO")}
_SIMULATOR_OF = {name: LABELS[sim] for (sim, _), name in RESULT_BENCHMARKS.items()}


@dataclass(frozen=True)
class Claim:
    key: str
    text: str
    paper: str
    effect: float | None     # the paper's effect in the measured unit (None: no paper number)
    kind: str                # success | probe | videopred | similarity
    benchmark: str           # of the paper's number (LIBERO, LIBERO-Plus, RoboTwin); "" = none
    condition: str = "clean"
    against: str = "control"  # control | random_control
    unit: str = "points"


CLAIMS = (
    Claim("in_distribution", "Alignment improves in-distribution success modestly",
          "LIBERO 98.2 → 98.6 % (+0.4 points)", 0.4, "success", "LIBERO", "clean"),
    Claim("shift_average", "Alignment improves success strongly under distribution shift",
          "LIBERO-Plus average 62.2 → 71.0 % (+8.8 points)", 8.8, "success", "LIBERO-Plus", AVERAGE),
    Claim("camera", "The largest gain is under camera perturbation",
          "LIBERO-Plus camera 27.9 → 45.2 % (+17.3 points)", 17.3, "success", "LIBERO-Plus", "camera"),
    Claim("not_regularisation", "The gain needs the 4D teacher: aligning to a random target of the "
          "same shape does not give it", "not tested in the paper (control of this experiment)", None,
          "success", "", AVERAGE, "random_control"),
    Claim("probe_dest", "Destinations are easier to read from the aligned block",
          "destination Top-1 0.415 → 0.449 (LIBERO)", 0.034, "probe", "LIBERO", "dest", unit="Top-1"),
    Claim("probe_f2f", "Frame-to-frame motion is easier to read from the aligned block",
          "frame-to-frame Top-1 0.404 → 0.420 (LIBERO)", 0.016, "probe", "LIBERO", "f2f", unit="Top-1"),
    Claim("videopred", "Video prediction improves under perturbation",
          "PSNR 19.22 → 21.44 dB, SSIM 0.75 → 0.83 (LIBERO-Plus)", 2.22, "videopred", "LIBERO-Plus",
          AVERAGE, unit="dB"),
    Claim("difference_similarity", "An unaligned WAM's frame-to-frame feature differences resemble "
          "the 4D teacher more than its features do", "Fig. 2 (RoboTwin; qualitative)", None,
          "similarity", "RoboTwin", unit="correlation"),
)


class CrossBenchmark(Wam4dError):
    """A claim paired with a result of another benchmark that is not a declared analogue of it."""


@dataclass(frozen=True)
class Match:
    """How a claim meets a result: directly (the same benchmark) or through a declared analogue."""

    claim: Claim
    result: str   # the result's benchmark (RESULT_BENCHMARKS), "" = unknown
    direct: bool

    def __post_init__(self) -> None:
        same = self.claim.benchmark in ("", self.result)
        about = (f"claim {self.claim.key!r} is about {self.claim.benchmark}; the result is "
                 f"{self.result or 'of an unknown benchmark'}")
        if self.direct and not same:
            raise CrossBenchmark(f"{about}: a result of another benchmark is never a direct check")
        if not self.direct and (same or self.result not in ANALOGUES.get(self.claim.benchmark, ())):
            raise CrossBenchmark(f"{about}, neither that benchmark nor a declared analogue of it")

    @property
    def label(self) -> str:
        """'' for a direct match, else e.g. 'Meta-World analogue, indirect'."""
        return "" if self.direct else f"{_SIMULATOR_OF[self.result]} analogue, indirect"


def match(claim: Claim, result: str) -> Match:
    """The match of ``claim`` with a result of benchmark ``result``; :class:`CrossBenchmark` when
    the result is neither the claim's benchmark nor a declared analogue of it."""
    return Match(claim, result, claim.benchmark in ("", result))


def simulator(plan: Any) -> str:
    """The simulator the experiment's results come from (metaworld | libero); '' when unknown
    (a given dataset without provenance)."""
    from wam4d.compare.plan import arm_config

    exp = plan.exp
    cfg = arm_config(exp, exp.arm(exp.control))
    if cfg.eval.benchmark:
        return cfg.eval.benchmark
    if not exp.dataset:
        return cfg.collect.benchmark
    from wam4d.store.dataset_meta import read_collect_provenance

    prov = (read_collect_provenance(plan.dataset) if plan.dataset else None) or {}
    name = prov.get("benchmark") or prov.get("source")
    return str(name) if name in BENCHMARKS else ""


def aligns(exp: Any, arm: str) -> bool:
    """Whether ``arm`` trains the WAM with an alignment loss (the claims are about that)."""
    from wam4d.compare.plan import arm_config

    train = arm_config(exp, exp.arm(arm)).train
    weights = (train.align.lambda_motion, train.align.lambda_dest)
    return train.trainer == "wam4d" and train.mode != "baseline" and max(weights) > 0


def result_benchmark(claim: Claim, sim: str, perturbations: tuple[str, ...]) -> str:
    """The benchmark of the result ``claim`` is measured on, in an experiment on ``sim``."""
    if claim.kind == "success":
        perturbed = claim.condition != "clean"
    elif claim.kind == "videopred":
        perturbed = bool(perturbations)  # the perturbed average where there is one, else clean
    else:  # probes and similarity read the dataset's (clean) windows
        perturbed = False
    return RESULT_BENCHMARKS.get((sim, perturbed), "")


def _scale(claim: Claim) -> float:
    return 100.0 if claim.kind == "success" else 1.0


def _no_width(d: stats.Difference) -> bool:
    return bool(d.hi - d.lo <= 1e-12 * max(1.0, abs(d.mean)))


def verdict(d: stats.Difference | None, claim: Claim, m: Match) -> str:
    """Verdict of one measured difference (effect in the claim's unit; positive = the paper's side).
    Through an analogue (``m`` not direct) it is prefixed with the label (``Meta-World analogue,
    indirect: ...``) and sets the paper's number on its own benchmark."""
    if m.claim != claim:
        raise ValueError(f"the match is of claim {m.claim.key!r}, not {claim.key!r}")
    if d is None or not np.isfinite(d.mean):
        return "not measured yet"
    lead = "" if m.direct else f"{m.label}: "
    here, on = ("", "") if m.direct else (" here", f" on {claim.benchmark}")
    s = _scale(claim)
    if not (np.isfinite(d.lo) and np.isfinite(d.hi)):
        return f"{lead}cannot resolve: one seed gives no interval (Δ {s * d.mean:+.3g})"
    if _no_width(d):
        # Every seed gave the same difference: both arms sat at the same floor or ceiling on
        # every paired episode (or seed), so the interval measures nothing about an effect.
        return (f"{lead}cannot resolve: every seed gives Δ {s * d.mean:+.3g} {claim.unit} (the arms "
                "share a floor or ceiling; the interval has no width)")
    if d.lo > 0:
        text = f"{lead}**supports** the direction" if claim.effect is not None or lead else "**supports**"
        if claim.effect is not None:
            text += f" (Δ {s * d.mean:+.3g}{here} vs the paper's {claim.effect:+.3g} {claim.unit}{on})"
        return text
    if d.hi < 0:
        return f"{lead}**contradicts**: the interval lies below zero (Δ {s * d.mean:+.3g} {claim.unit})"
    text = f"{lead}cannot resolve: the interval [{s * d.lo:+.3g}, {s * d.hi:+.3g}] contains zero"
    if claim.effect is not None:
        if s * d.hi < claim.effect:
            text += f", and excludes an effect as large as the paper's ({claim.effect:+.3g} {claim.unit}{on})"
        else:
            text += f"; the paper's effect ({claim.effect:+.3g} {claim.unit}{on}) is inside it too"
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


def _measured_on(m: Match) -> str:
    if not m.claim.benchmark:  # the experiment's own contrast: no paper benchmark to meet
        return m.result
    return f"{m.result} ({'direct' if m.direct else 'indirect'})"


def claims_section(a: Any, complete: bool) -> str:
    """Markdown: one row per claim and compared arm, with the benchmark measured on, the verdict and
    the reason; one row per claim this experiment's benchmark cannot check."""
    from wam4d.figures import markdown_table

    exp = a.exp
    method = exp.roles.get("method", "")
    unaligned = [x for x in a.others if not aligns(exp, x)]
    order = ([method] if method in a.others else []) + [x for x in a.others
                                                         if x != method and x not in unaligned]
    sim = simulator(a.plan)
    approx = [p for p in exp.perturbations if p in ("light", "background")] if sim == "libero" else []
    rows = []
    for claim in CLAIMS:
        result = result_benchmark(claim, sim, exp.perturbations)
        try:
            m = match(claim, result)
        except CrossBenchmark as e:
            rows.append([claim.text, claim.paper, f"{result or 'unknown'} (refused)", "–", "–",
                         f"**not checked**: {e}", "", ""])
            continue
        if claim.kind == "similarity":
            d = _similarity_gap(a)
            rows.append([claim.text, claim.paper, _measured_on(m),
                         f"`{exp.control}` (difference − feature similarity)",
                         _cell(d, 1.0), verdict(d, claim, m), "", _why(a, claim, d)])
            continue
        arms = order if claim.against == "control" else [x for x in order if x != exp.roles.get(
            "random_control")]
        for arm in arms:
            d, other = measure(a, claim, arm)
            if not other or (d is None and claim.kind == "success" and claim.condition == "camera"
                             and "camera" not in exp.perturbations):
                continue
            rows.append([claim.text, claim.paper, _measured_on(m), f"`{arm}` − `{other}`",
                         _cell(d, _scale(claim)), verdict(d, claim, m),
                         _cell(secondary(a, claim, arm, other), _scale(claim)), _why(a, claim, d)])
    note = ("" if complete else "**Provisional**: the experiment is not finished; these verdicts use "
            "the finished runs only and may change.\n\n")
    if unaligned:
        note += ("Arms that align no layer to a teacher (`train.mode: baseline`, both alignment "
                 "weights 0, or another trainer) test no claim about alignment and are not "
                 f"compared with the claims: {', '.join(f'`{x}`' for x in unaligned)}.\n\n")
    return (note + "Verdicts come from the 95 % t intervals over training seeds alone (S − 1 degrees "
            "of freedom; the p-values, Holm's adjustment and the detectable differences use the same "
            "interval). The crossed bootstrap is shown for comparison only: at few seeds it is too "
            "narrow (it resamples only S seed values and uses no t quantile) and it decides nothing. "
            "`method` = the paper's form of 4D-WAM in this experiment"
            + (f" (`{method}`)" if method else "") + ". A claim is checked directly only against a "
            "result of its own benchmark (*measured on*; LIBERO-Plus = LIBERO under perturbation). A "
            "result of another simulator stands in only as a declared analogue (clean Meta-World for "
            "LIBERO, perturbed Meta-World for LIBERO-Plus, either simulator for RoboTwin's qualitative "
            "figure), marked *indirect* there and in the verdict; any other pairing is not checked."
            + (f" Of the LIBERO-Plus dimensions, {' and '.join(approx)} are this project's "
               "approximations (eval/README.md)." if approx else "") + "\n\n"
            + markdown_table(["claim", "paper", "measured on", "comparison", "Δ [95 % CI]", "verdict",
                              "crossed bootstrap (secondary)", "why"], rows))


def _cell(d: stats.Difference | None, scale: float) -> str:
    if d is None or not np.isfinite(d.mean):
        return "–"
    if not (np.isfinite(d.lo) and np.isfinite(d.hi)):
        return f"{scale * d.mean:+.3g}"
    return f"{scale * d.mean:+.3g} [{scale * d.lo:+.3g}, {scale * d.hi:+.3g}]"


__all__ = ["ANALOGUES", "CLAIMS", "RESULT_BENCHMARKS", "Claim", "CrossBenchmark", "Match", "claims_section",
           "match", "measure", "result_benchmark", "secondary", "simulator", "verdict"]
