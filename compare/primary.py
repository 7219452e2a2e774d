"""Contrasts fixed before any run: each arm's own null, and the experiment's primary family.

An arm may name its own null (``own_null: shuffled_geometric``: the same losses on
targets without correspondence), so that a design with several teachers sets
each against a null of its own statistics instead of one shared random
control. ``primary`` names the contrasts the experiment is built to answer, on
one condition, written before the first run::

    primary:
      condition: average          # clean, a perturbation, or average (the perturbed mean)
      contrasts: [geometric - shuffled_geometric, oracle - baseline]

The report gives them first, with Holm's adjustment over that family alone;
every other table is secondary.
"""

from __future__ import annotations

import math
from typing import Any

from wam4d.compare.data import AVERAGE
from wam4d.configtools import ConfigError


def read_nulls(arms: list[Any], where: str) -> None:
    """Each ``own_null`` names another arm, which has no null of its own."""
    names = {a.name: a for a in arms}
    for a in arms:
        if not a.null:
            continue
        if a.null not in names or a.null == a.name:
            raise ConfigError(f"{where}: arm {a.name}: own_null {a.null!r} is not another arm "
                              f"({', '.join(n for n in names if n != a.name)})")
        if names[a.null].null:
            raise ConfigError(f"{where}: arm {a.name}: its null {a.null} names a null of its own; "
                              "a null is compared, not compared against")


def read_primary(doc: Any, arms: list[str], perturbations: tuple[str, ...], where: str
                 ) -> tuple[str, tuple[tuple[str, str], ...]]:
    """``primary: {condition, contrasts: ["A - B", ...]}`` -> (condition, ((A, B), ...))."""
    if doc is None:
        return AVERAGE, ()
    if not isinstance(doc, dict) or set(doc) - {"condition", "contrasts"}:
        raise ConfigError(f"{where}: primary: a mapping with condition and contrasts, got {doc!r}")
    condition = str(doc.get("condition", AVERAGE))
    allowed = ["clean", *perturbations, *([AVERAGE] if perturbations else [])]
    if condition not in allowed:
        raise ConfigError(f"{where}: primary.condition: {condition!r} is not one of {', '.join(allowed)}")
    items = doc.get("contrasts")
    if not isinstance(items, list) or not items:
        raise ConfigError(f"{where}: primary.contrasts: a list of 'ARM - OTHER', got {items!r}")
    out = []
    for item in items:
        parts = [p.strip() for p in str(item).split(" - ")]
        if len(parts) != 2 or parts[0] == parts[1] or not all(p in arms for p in parts):
            raise ConfigError(f"{where}: primary.contrasts: {item!r} is not 'ARM - OTHER' of two "
                              f"different arms ({', '.join(arms)})")
        out.append((parts[0], parts[1]))
    if len(set(out)) != len(out):
        raise ConfigError(f"{where}: primary.contrasts: {items!r} names a contrast twice")
    return condition, tuple(out)


def own_nulls(exp: Any) -> list[tuple[str, str]]:
    """(arm, its null) for every arm that names one."""
    return [(a.name, a.null) for a in exp.arms if a.null]


def primary_section(a: Any) -> str:
    """The primary family's paired differences (t over seeds), Holm-adjusted over the family."""
    from wam4d import stats
    from wam4d.compare.analysis import diff_cell, md_table, num_cell

    exp = a.exp
    rows, pvals = [], []
    for arm, other in exp.primary:
        d = a.difference(arm, other, exp.primary_condition)
        seeds = len(a.seeds(a.res.suite, arm, other))
        rows.append([f"`{arm}` − `{other}`", str(seeds), diff_cell(d),
                     num_cell(d.p if d is not None else float("nan"), 3)])
        pvals.append(d.p if d is not None else float("nan"))
    keep = stats.holm(pvals)
    for row, k, p in zip(rows, keep, pvals, strict=True):
        row.append("yes" if k else ("no" if math.isfinite(p) else "–"))
    where = "the perturbed average" if exp.primary_condition == AVERAGE else exp.primary_condition
    head = (f"The {len(rows)} contrasts this experiment was designed to answer, fixed before its "
            f"first run, on {where} (success points, 95 % t interval over training seeds, S − 1 "
            "df); Holm's adjustment over this family only.\n")
    return head + "\n" + md_table(["contrast", "seeds", "Δ [95 %]", "p", "after Holm"], rows)


__all__ = ["own_nulls", "primary_section", "read_nulls", "read_primary"]
