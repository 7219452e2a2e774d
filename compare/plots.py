"""Pictures of a comparison: success per condition, paired differences, layer similarity,
training curves. Each function draws what the finished runs hold (an empty note otherwise)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path


def arm_colour(arm: str, arms: list[str]) -> Any:
    """One colour per arm, by its place in the experiment, so that every plot agrees."""
    colours = _plt().rcParams["axes.prop_cycle"].by_key()["color"]
    return colours[arms.index(arm) % len(colours)] if arm in arms else "black"


def _empty(path: Path, text: str) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4, 1.2))
    ax.axis("off")
    ax.text(0.5, 0.5, text, ha="center", va="center", fontsize=9)
    return _save(fig, path)


def success_plot(a: Any, path: Path) -> Path:
    """Grouped bars: success % per condition and arm, with 95 % Wilson whiskers."""
    from wam4d import stats

    rows, errs = {}, {}
    for arm in a.arms:
        for c in a.conditions:
            k, n, _ = a.rate(arm, c)
            if n:
                lo, hi = stats.rate_interval(k, n)
                rows.setdefault(arm, {})[c] = k / n
                errs.setdefault(arm, {})[c] = (lo, hi)
    if not rows:
        return _empty(path, "no finished evaluation yet")
    from wam4d.figures import bar_plot

    return bar_plot(rows, a.conditions, path, title=f"{a.exp.name}: success per condition "
                    "(all finished seeds, 95 % Wilson)", errors=errs,
                    colours={arm: arm_colour(arm, list(a.arms)) for arm in rows})


def difference_plot(a: Any, path: Path) -> Path:
    """Forest plot: paired difference to the control per condition, one marker per arm."""
    from wam4d.compare.data import AVERAGE

    conds = a.conditions + ([AVERAGE] if a.exp.perturbations else [])
    points = []
    for j, arm in enumerate(a.others):
        for i, c in enumerate(conds):
            d = a.difference(arm, a.exp.control, c)
            if d is not None and np.isfinite(d.mean):
                points.append((i, j, arm, d))
    if not points:
        return _empty(path, "no paired runs yet")
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 0.45 * len(conds) + 1.4))
    n = max(1, len(a.others))
    for i, j, arm, d in points:
        y = i + (j - (n - 1) / 2) * 0.8 / n
        lo, hi = 100 * d.lo, 100 * d.hi
        ax.errorbar([100 * d.mean], [y], xerr=[[100 * d.mean - lo], [hi - 100 * d.mean]], fmt="o",
                    color=arm_colour(arm, list(a.arms)), capsize=2, ms=4,
                    label=arm if i == min(p[0] for p in points if p[1] == j) else None)
    ax.axvline(0, color="grey", lw=0.8)
    ax.set_yticks(range(len(conds)), [c.capitalize() for c in conds], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel(f"success difference to {a.exp.control} (points, 95 % t over seeds)")
    ax.legend(fontsize=7)
    return _save(fig, path)


def similarity_plot(curves: dict[str, dict[str, Any]], path: Path, arms: list[str]) -> Path:
    """Similarity to the reference teacher by block: features (dashed) and differences (solid);
    ``arms`` (the experiment's order) fixes each arm's colour."""
    if not curves:
        return _empty(path, "no finished similarity run yet")
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    for arm, c in curves.items():
        col = arm_colour(arm, arms)
        ax.plot(c["blocks"], c["difference"], "o-", color=col, label=f"{arm}: frame differences")
        ax.plot(c["blocks"], c["absolute"], "s--", color=col, alpha=0.7, label=f"{arm}: features")
    ax.axhline(0, color="grey", lw=0.6)
    ax.set_xlabel("DiT block")
    ax.set_ylabel("similarity to teacher")
    ax.set_title("WAM vs reference teacher by layer (mean over seeds)", fontsize=9)
    ax.legend(fontsize=6)
    return _save(fig, path)


def training_plot(train: dict[str, dict[str, Any]], path: Path, arms: list[str]) -> Path:
    """Total training loss (and validation loss where logged) of every finished run;
    ``arms`` (the experiment's order) fixes each arm's colour."""
    if not train:
        return _empty(path, "no finished training run yet")
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    for name, run in sorted(train.items()):
        arm = name.rsplit("-s", 1)[0]
        col = arm_colour(arm, arms)
        curve = run.get("curve", [])
        label = arm if name.endswith(f"-s{min(int(n.rsplit('-s', 1)[1]) for n in train if n.startswith(arm + '-s'))}") else None
        axes[0].plot([c["step"] for c in curve], [c.get("loss/total", np.nan) for c in curve], color=col,
                     alpha=0.7, label=label)
        val = [c for c in curve if "val/total" in c]
        axes[1].plot([c["step"] for c in val], [c["val/latent"] + c["val/action"] if "val/latent" in c
                                                else c["val/total"] for c in val], "o-", color=col,
                     alpha=0.7, label=label)
        ratio = [c for c in curve if c.get("grad/align_ratio", 0) > 0]
        if ratio:
            axes[2].plot([c["step"] for c in ratio], [c["grad/align_ratio"] for c in ratio],
                         color=col, alpha=0.7, label=label)
    axes[0].set_title("training loss (total, incl. alignment)", fontsize=9)
    axes[1].set_title("validation loss (latent + action)", fontsize=9)
    axes[2].set_title("gradient ratio ||grad(lambda L_align)|| / ||grad(L_latent + L_action)||",
                      fontsize=8)
    axes[2].axhspan(0.1, 0.3, color="grey", alpha=0.15, lw=0)
    for ax in axes:
        ax.set_xlabel("step")
        ax.set_yscale("log")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    return _save(fig, path)


__all__ = ["difference_plot", "similarity_plot", "success_plot", "training_plot"]
