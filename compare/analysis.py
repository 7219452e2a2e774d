"""The compare report's figures: every finished run's data, paired between arms.

:class:`Analysis` holds the loaded results of an experiment and answers the
questions every table asks (success per arm and condition, paired differences
with the t interval over seed means, Holm-adjusted; the crossed bootstrap as a
secondary figure); the cell formatters keep every table alike.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from wam4d import stats
from wam4d.compare.data import AVERAGE, Results, outcome_matrix, units_of


def pct_cell(x: float) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{100 * x:.1f}"


def num_cell(x: float, digits: int = 3) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def md_table(header: list[str], rows: list[list[Any]]) -> str:
    from wam4d.figures import markdown_table

    return markdown_table(header, rows) if rows else "_no finished runs yet_\n"


def diff_cell(d: stats.Difference | None, scale: float = 100.0, digits: int = 1,
              mark: bool = True) -> str:
    """``Δ [lo, hi]`` with **\\*** when the interval excludes zero (``mark``: a verdict)."""
    if d is None or not np.isfinite(d.mean):
        return "–"
    lo = "–" if not np.isfinite(d.lo) else f"{scale * d.lo:+.{digits}f}"
    hi = "–" if not np.isfinite(d.hi) else f"{scale * d.hi:+.{digits}f}"
    star = " **\\***" if mark and d.distinguishable else ""
    return f"{scale * d.mean:+.{digits}f} [{lo}, {hi}]{star}"


class Analysis:
    """Statistics of the finished runs of one plan."""

    def __init__(self, plan: Any, res: Results):
        self.plan, self.exp, self.res = plan, plan.exp, res
        self.arms = [a.name for a in self.exp.arms]
        self.others = [a for a in self.arms if a != self.exp.control]
        self.conditions = ["clean", *self.exp.perturbations]
        self.diffs: dict[tuple[str, str, str], stats.Difference] = {}

    def seeds(self, table: dict[str, Any], *arms: str) -> list[int]:
        """Training seeds with a finished run for every one of ``arms``."""
        return [s for s in self.exp.seeds if all(f"{a}-s{s}" in table for a in arms)]

    # -- success -------------------------------------------------------------------
    def rate(self, arm: str, condition: str) -> tuple[int, int, list[float]]:
        seeds = self.seeds(self.res.suite, arm)
        k = n = 0
        per_seed = []
        for s in seeds:
            rows = [r for r in self.res.suite[f"{arm}-s{s}"] if r["condition"] == condition]
            k += sum(r["success"] for r in rows)
            n += len(rows)
            per_seed.append(sum(r["success"] for r in rows) / len(rows) if rows else float("nan"))
        return k, n, per_seed

    def matrix(self, table: dict[str, Any], arm: str, other: str, condition: str, value: str
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
        """Paired [seeds, units] arrays of ``arm`` and ``other`` and the task of each unit."""
        seeds = self.seeds(table, arm, other)
        conds = list(self.exp.perturbations) if condition == AVERAGE else [condition]
        names = [f"{a}-s{s}" for a in (arm, other) for s in seeds]
        mats_a, mats_b = [], []
        units = units_of(table, names, conds[0]) if conds else []
        for c in conds:
            units = [u for u in units if u in set(units_of(table, names, c))]
        self._check_pairing(table, names, conds, units)
        for c in conds:
            mats_a.append(outcome_matrix(table, arm, seeds, c, value, units))
            mats_b.append(outcome_matrix(table, other, seeds, c, value, units))
        if not mats_a:
            return np.zeros((0, 0)), np.zeros((0, 0)), np.zeros(0), seeds
        a, b = np.mean(mats_a, axis=0), np.mean(mats_b, axis=0)
        return a, b, np.array([t for t, _ in units]), seeds

    def _check_pairing(self, table: dict[str, Any], names: list[str], conds: list[str],
                       units: list[tuple[str, int]]) -> None:
        want = set(units)
        seen: dict[tuple[str, str, int], int] = {}
        for n in names:
            for r in table.get(n, []):
                key = (r["condition"], r["task"], r["episode"])
                if r["condition"] in conds and (r["task"], r["episode"]) in want:
                    if seen.setdefault(key, r["seed"]) != r["seed"]:
                        raise ValueError(f"{n}: episode {key} started from seed {r['seed']}, another "
                                         f"run from {seen[key]}: the runs are not paired")

    def difference(self, arm: str, other: str, condition: str, table: str = "suite",
                   value: str = "success") -> stats.Difference | None:
        """The primary paired difference: t over the seed-level means (S - 1 df)."""
        return self._paired("t", arm, other, condition, table, value)

    def bootstrap(self, arm: str, other: str, condition: str, table: str = "suite",
                  value: str = "success") -> stats.Difference | None:
        """The crossed bootstrap of the same difference: a secondary figure, never a verdict
        (too narrow at few seeds, see :mod:`wam4d.stats`)."""
        return self._paired("bootstrap", arm, other, condition, table, value)

    def _paired(self, method: str, arm: str, other: str, condition: str, table: str,
                value: str) -> stats.Difference | None:
        key = (arm, other, f"{table}:{condition}:{value}:{method}")
        if key not in self.diffs:
            a, b, strata, seeds = self.matrix(getattr(self.res, table), arm, other, condition, value)
            if not a.size:
                return None
            self.diffs[key] = (stats.seed_t(a, b) if method == "t" else stats.paired_bootstrap(
                a, b, strata, n_boot=self.exp.bootstrap, seed=self.exp.stats_seed))
        return self.diffs[key]

    # -- per-run metrics ---------------------------------------------------------------
    def per_seed(self, table: str, arm: str, getter: Any) -> dict[int, float]:
        data = getattr(self.res, table)
        out = {}
        for s in self.seeds(data, arm):
            try:
                out[s] = float(getter(data[f"{arm}-s{s}"]))
            except (KeyError, TypeError, ValueError):
                continue
        return out

    def seed_difference(self, table: str, arm: str, other: str, getter: Any) -> stats.Difference | None:
        a, b = self.per_seed(table, arm, getter), self.per_seed(table, other, getter)
        common = [s for s in a if s in b]
        if not common:
            return None
        return stats.paired_t(np.array([a[s] for s in common]), np.array([b[s] for s in common]))


# -- sections ------------------------------------------------------------------------
