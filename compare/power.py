"""``wam4d compare EXPERIMENT.yaml --power-from RESULTS_DIR``: size a design from a finished one.

Reads the kept per-episode outcomes of a finished pilot or study
(``RESULTS_DIR/data/per_run/<arm>-s<seed>/suite.csv``), splits the variance of
each paired difference the experiment will test into its training-seed and
episode parts (:func:`wam4d.stats.variance_components`), and prints the seeds
and episodes per task that detect a given difference at 80 % power with the
same test the report uses: t over the seed means, S - 1 degrees of freedom. A
seed SD measured on few seeds is itself uncertain, so its 95 % interval is
printed, with the seeds needed if the SD is at the interval's top.

A design whose arms have no runs yet (a new recipe) is sized from a stand-in
pair (``--stand-in ARM OTHER``): two arms of the source whose expected outcomes
are the same, so that their paired difference carries the variance of two
independently trained arms and no effect; every contrast is sized from it.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from wam4d import stats
from wam4d.compare.data import AVERAGE, KEPT_FILES, RUN_DIR, outcome_matrix, read_rows, units_of
from wam4d.compare.plan import Experiment, arm_config
from wam4d.compare.primary import own_nulls
from wam4d.errors import Wam4dError

MIN_SEEDS = 5        # fewer seeds than this: the seed variance is too uncertain to plan on
LIMIT = 100_000      # seeds or episodes beyond this are reported as "more than"


def load_suites(results: Path) -> dict[str, list[dict[str, Any]]]:
    """Per-episode outcomes of every kept run of a results folder: ``arm-s<seed>`` -> rows."""
    root = results / "data" / RUN_DIR
    runs = {p.name: p / KEPT_FILES["suite"] for p in sorted(root.glob("*-s*"))
            if re.fullmatch(r"[A-Za-z0-9_]+-s\d+", p.name)}
    out = {name: read_rows(path) for name, path in runs.items() if path.exists()}
    if not out:
        raise Wam4dError(f"{root}: no kept suite.csv of a finished run; give the results folder of a "
                         "finished pilot or study (the one holding data/per_run/)")
    return out


def paired(suites: dict[str, list[dict[str, Any]]], arm: str, other: str, conditions: list[str]
           ) -> tuple[np.ndarray, np.ndarray, int]:
    """[seeds, units] outcomes of ``arm`` and ``other`` on their shared seeds and episodes, each
    unit averaged over ``conditions``; and the number of tasks."""
    seeds = sorted({int(n.rsplit("-s", 1)[1]) for n in suites if n.rsplit("-s", 1)[0] == arm}
                   & {int(n.rsplit("-s", 1)[1]) for n in suites if n.rsplit("-s", 1)[0] == other})
    names = [f"{a}-s{s}" for a in (arm, other) for s in seeds]
    units = set(units_of(suites, names, conditions[0])) if seeds else set()
    for c in conditions[1:]:
        units &= set(units_of(suites, names, c))
    keep = sorted(units)
    if not keep:
        return np.zeros((0, 0)), np.zeros((0, 0)), 0
    a = np.mean([outcome_matrix(suites, arm, seeds, c, "success", keep) for c in conditions], axis=0)
    b = np.mean([outcome_matrix(suites, other, seeds, c, "success", keep) for c in conditions], axis=0)
    return a, b, len({t for t, _ in keep})


def episodes_needed(effect: float, comp: stats.Components, tasks: int, seeds: int) -> int:
    """Fewest episodes per task with which ``seeds`` seeds detect ``effect``; LIMIT + 1 if none."""
    def ok(e: int) -> bool:
        se = math.sqrt(comp.seed_mean_var(tasks * e) / seeds)
        return stats.t_power(effect, se, seeds - 1) >= stats.POWER

    if seeds < 2 or not ok(LIMIT):
        return LIMIT + 1
    lo, hi = 1, 1
    while not ok(hi):
        lo, hi = hi + 1, 2 * hi
    while lo < hi:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if ok(mid) else (mid + 1, hi)
    return hi


def _count(n: int) -> str:
    return f"> {LIMIT:,}" if n > LIMIT else str(n)


def contrasts(exp: Experiment, arms: set[str]) -> list[tuple[str, str]]:
    """The report's contrasts: the primary family when there is one; else every arm against the
    control, the others against the null and each against its own null."""
    null = exp.roles.get("random_control", "")
    out = list(exp.primary)
    if not out:
        out = [(a.name, exp.control) for a in exp.arms if a.name != exp.control]
        out += [(a.name, null) for a in exp.arms if null and a.name not in (exp.control, null)]
        out += [x for x in own_nulls(exp) if x not in out]
    return [(a, b) for a, b in out if a in arms and b in arms]


def power_report(exp: Experiment, results: Path, effect: float,
                 stand_in: tuple[str, str] | None = None) -> str:
    """The planner's text: variance components per contrast and condition, seeds and episodes;
    with ``stand_in``, every contrast is sized from that pair of the source's arms."""
    suites = load_suites(Path(results))
    arms = {n.rsplit("-s", 1)[0] for n in suites}
    if stand_in is not None and not set(stand_in) <= arms:
        raise Wam4dError(f"--stand-in {' '.join(stand_in)}: {results} has kept runs of "
                         f"{', '.join(sorted(arms))} only; name two of them")
    have = {r["condition"] for rows in suites.values() for r in rows}
    perts = [c for c in exp.perturbations if c in have]
    conds: list[tuple[str, list[str]]] = [("clean", ["clean"])] if "clean" in have else []
    if perts:
        conds.append((AVERAGE, perts))
    if "camera" in perts:
        conds.append(("camera", ["camera"]))
    ev = arm_config(exp, exp.arm(exp.control)).eval
    n_plan, e_plan = len(exp.seeds), int(ev.episodes_per_task)
    pairs = contrasts(exp, arms if stand_in is None else {a.name for a in exp.arms})
    missing = sorted({a.name for a in exp.arms} - arms) if stand_in is None else []
    lines = [f"Power of {exp.path} ({n_plan} seeds, {e_plan} episodes per task) from the runs kept in "
             f"{results}: paired t over seed means (S - 1 df), two-sided 5 %, "
             f"{100 * stats.POWER:.0f} % power, to detect {effect:g} points.",
             "Seed-mean SD: of a seed's mean paired difference at the source's episodes, with its "
             "95 % interval (chi-square, S - 1 df). It splits into the seed term (seed SD) and one "
             "episode's SD: seed-mean SD² = seed SD² + episode SD² / episodes. Unlimited episodes "
             "leave the seed term alone.",
             ""]
    if stand_in is not None:
        lines[-1:] = [f"Every contrast ({', '.join(f'{a} − {b}' for a, b in pairs)}) is sized from the "
                      f"stand-in pair {stand_in[0]} − {stand_in[1]}, whose expected difference is "
                      "0: its variance is that of two independently trained arms.", ""]
        pairs = [stand_in]
    if missing:
        lines.append(f"Arms of the experiment without kept runs there (not sized): {', '.join(missing)}.\n")
    header = ["contrast", "condition", "seeds", "Δ (points)", "seed-mean SD [95 %]", "seed SD",
              "episode SD", f"detectable, {n_plan} x {e_plan}", f"seeds needed at {e_plan} ep/task",
              "if the SD is at its 95 % top",
              "with unlimited episodes", f"ep/task needed with {n_plan} seeds"]
    rows, few = [], 0
    for arm, other in pairs:
        for cname, cs in conds:
            a, b, tasks = paired(suites, arm, other, cs)
            if not a.size:
                continue
            comp = stats.variance_components(a, b)
            few = max(few, MIN_SEEDS - comp.n_seeds)
            rows.append([f"{arm} − {other}", cname, str(comp.n_seeds), f"{100 * comp.mean:+.1f}",
                         *_sized(comp, tasks, effect / 100, n_plan, e_plan)])
    if not rows:
        raise Wam4dError(f"{results}: no contrast of {exp.path} has paired runs there")
    from wam4d.figures import markdown_table

    lines.append(markdown_table(header, rows))
    if few > 0:
        lines.append(f"WARNING: some variances come from fewer than {MIN_SEEDS} seeds. A seed SD from S "
                     "seeds has S - 1 degrees of freedom: its 95 % interval (above) reaches 6.3x the "
                     "estimate at 3 seeds and 2.9x at 5; size the design from its top, or measure "
                     "more seeds first. With one seed the seed term is not measured at all.")
    return "\n".join(lines)


def _sized(comp: stats.Components, tasks: int, effect: float, n_plan: int, e_plan: int) -> list[str]:
    """The table cells of one contrast: SDs (points), detectable difference, seeds and episodes."""
    ep = f"{100 * comp.episode_sd:.1f}"
    if comp.n_seeds < 2:
        return ["– (one seed)", "unknown", ep, "–", "–", "–", "–", "–"]
    lo, hi = stats.sd_interval(comp.seed_mean_sd, comp.n_seeds - 1)
    v_plan = comp.seed_mean_var(tasks * e_plan)
    top = (hi / comp.seed_mean_sd) ** 2 if comp.seed_mean_sd > 0 else 1.0
    det = stats.detectable(math.sqrt(v_plan / n_plan), n_plan - 1) if n_plan > 1 else float("nan")
    return [f"{100 * comp.seed_mean_sd:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]", f"{100 * comp.seed_sd:.1f}", ep,
            f"{100 * det:.1f}" if np.isfinite(det) else "–",
            _count(stats.seeds_needed(effect, v_plan, limit=LIMIT)),
            _count(stats.seeds_needed(effect, v_plan * top, limit=LIMIT)),
            _count(stats.seeds_needed(effect, comp.seed_sd ** 2, limit=LIMIT)),
            _episodes(effect, comp, tasks, n_plan)]


def _episodes(effect: float, comp: stats.Components, tasks: int, seeds: int) -> str:
    if stats.seeds_needed(effect, comp.seed_sd ** 2, limit=LIMIT) > seeds:
        return "none (the seed term alone needs more seeds)"
    return _count(episodes_needed(effect, comp, tasks, seeds))


__all__ = ["MIN_SEEDS", "contrasts", "episodes_needed", "load_suites", "paired", "power_report"]
