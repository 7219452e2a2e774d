"""What a researcher must hear about a training run, read from what the run records.

Three checks, each on the run directory's own files (the run metadata in
``train_config.yaml`` and the logged ``metrics.jsonl``), so :func:`train`
logs them as warnings (the split before the first step, the curves when it
finishes) and the run report shows the same ones:

- **small split**: fewer than ``MIN_VAL_EPISODES`` held-out episodes
  (:func:`small_split`) or fewer than
  :data:`MIN_VAL_WINDOWS` validation windows;
- **alignment loss does not move**: for ``loss/motion`` and ``loss/dest``, the
  relative change between the first and the last logged line (each the mean
  over one logging window of ``train.log_every`` steps),
  ``|last - first| / |first|``, is below :data:`FLAT_CHANGE` (a run that
  learns the alignment drops it by 50-70 % within 600 steps);
- **validation far above training**: at the last validation, a term's
  validation loss (EMA model, fixed noise) exceeds :data:`VAL_FACTOR` times its
  training loss of the same logging window.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

MIN_VAL_WINDOWS = 32  # fewer validation windows and the validation loss is a handful of samples
FLAT_CHANGE = 0.05  # relative change of an alignment loss, first to last logging window
VAL_FACTOR = 2.0  # validation loss over training loss of the same term
ALIGN_TERMS = ("loss/motion", "loss/dest")

# Fewer held-out episodes than this and a validation figure says more about which episodes
# were drawn than about the model (with 80 demonstrations, the default 10 % gives 8).
MIN_VAL_EPISODES = 4


def small_split(n_episodes: int, n_val: int, val_fraction: float, key: str = "val_fraction") -> str:
    """Why the held-out part of a split is too small to rely on ('' when it is not, or when no
    split was asked for); ``key`` names the setting in the advice."""
    if val_fraction <= 0 or n_val >= MIN_VAL_EPISODES:
        return ""
    return (f"{n_val} of {n_episodes} episodes held out ({key} {val_fraction:g}), fewer than "
            f"{MIN_VAL_EPISODES}: the validation figures depend on which episodes were drawn; "
            f"collect more episodes or raise {key}")


def split_warnings(meta: dict[str, Any], val_fraction: float) -> list[str]:
    """A held-out split too small for its validation loss to mean much (run metadata)."""
    n_val = len(meta["split"]["val"])
    out = []
    episodes = small_split(n_val + len(meta["split"]["train"]), n_val, val_fraction, "train.val_fraction")
    if episodes:
        out.append(f"train split: {episodes}")
    windows = meta["windows"]["val"]
    if val_fraction > 0 and windows < MIN_VAL_WINDOWS:
        out.append(f"train split: {windows} validation windows, fewer than {MIN_VAL_WINDOWS}: the "
                   "validation loss is an average of a handful of samples; raise train.val_windows "
                   "or hold out more episodes")
    return out


def flat_alignment_warnings(rows: list[dict[str, float]]) -> list[str]:
    """Alignment losses whose first and last logging windows differ by less than FLAT_CHANGE."""
    out = []
    for key in ALIGN_TERMS:
        pts = [(r["step"], r[key]) for r in rows if key in r]
        if len(pts) < 2:
            continue
        (s0, first), (s1, last) = pts[0], pts[-1]
        change = abs(last - first) / abs(first) if first else (0.0 if last == first else float("inf"))
        if change < FLAT_CHANGE:
            out.append(f"train: {key} does not move: {first:.4g} at step {s0}, {last:.4g} at step {s1} "
                       f"({100 * change:.1f} % change, below {100 * FLAT_CHANGE:.0f} %); the alignment "
                       "head is not learning (check train.lr, the loss weights and the cache's targets)")
    return out


def val_gap_warnings(rows: list[dict[str, float]]) -> list[str]:
    """Terms whose last validation loss exceeds VAL_FACTOR x the training loss beside it."""
    last = next((r for r in reversed(rows) if any(k.startswith("val/") for k in r)), None)
    if last is None:
        return []
    far = [(k[4:], last[k], last[f"loss/{k[4:]}"]) for k in sorted(last)
           if k.startswith("val/") and f"loss/{k[4:]}" in last and last[k] > VAL_FACTOR * last[f"loss/{k[4:]}"]]
    if not far:
        return []
    terms = ", ".join(f"{name} {val:.4g} vs {train:.4g} ({val / train:.1f}x)" for name, val, train in far)
    return [f"train: validation loss far above training loss at step {last['step']} (more than "
            f"{VAL_FACTOR:g}x): {terms}; the model fits its training episodes only (more data, fewer "
            "steps) or the EMA lags (train.ema)"]


def curve_warnings(rows: list[dict[str, float]]) -> list[str]:
    """The checks on the logged curves (alignment losses, validation gap)."""
    return flat_alignment_warnings(rows) + val_gap_warnings(rows)


def read_metrics(path: str | Path) -> list[dict[str, float]]:
    """The logged lines of ``metrics.jsonl`` (a torn last line is ignored)."""
    path = Path(path)
    rows = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def run_warnings(run_dir: str | Path) -> list[str]:
    """Every check on a finished (or interrupted) run directory."""
    import yaml

    run_dir = Path(run_dir)
    out: list[str] = []
    recorded = run_dir / "train_config.yaml"
    if recorded.exists():
        doc = yaml.safe_load(recorded.read_text())
        if doc.get("run"):
            out += split_warnings(doc["run"], float(doc["config"]["val_fraction"]))
    return out + curve_warnings(read_metrics(run_dir / "metrics.jsonl"))
