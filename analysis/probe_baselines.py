"""What a probe score means: baselines scored on the same held-out sources as every model.

* ``position_own`` -- position only, nothing moves: scores ``-d(i, j)``, the
  Euclidean distance in cells between the source's own cell i and cell j (its
  distribution ``softmax_j(-d)``, a decay of one cell); ties broken by a fixed
  seeded order.
* ``position_prior`` -- the best position-only predictor: for source cell i the
  mean target of all training sources at cell i (the train-set mean
  displacement distribution of that cell; uniform for a cell never seen),
  mixed with 0.1 % of the uniform distribution so that KL and CE stay finite.
* ``untrained`` -- the same probe on the same block of the WAM at
  initialisation (:func:`untrained_policy`).
* ``chance`` -- uniform scores, exactly: Top-k = k / N, rank = (N + 1) / 2,
  CE = log N, KL = log N - H(target).

A model above ``position_prior`` reads more than position from its block;
on a static scene both position baselines score Top-1 = 1.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from wam4d.fingerprint import digest

PRIOR_UNIFORM = 1e-3
TIE_ORDER_SEED = 0
BASELINES = ("position_own", "position_prior", "untrained", "chance")
LABELS = {"position_own": "position only: own cell", "position_prior": "position only: train prior",
          "untrained": "untrained WAM (initialisation)", "chance": "chance"}


@dataclass
class ProbeSet:
    """Probe pairs: inputs [M, Dh], target distributions [M, N], the source's cell [M], moving [M]."""

    x: np.ndarray
    target: np.ndarray
    cell: np.ndarray
    moving: np.ndarray

    def __len__(self) -> int:
        return len(self.target)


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


def scored(target: np.ndarray, logits: np.ndarray, moving: np.ndarray) -> dict[str, Any]:
    """Probe metrics over all sources (top level) and over the moving sources (``moving``)."""
    out: dict[str, Any] = distribution_metrics(target, logits)
    out["moving"] = distribution_metrics(target[moving], logits[moving]) if moving.any() else None
    out["sources"] = {"all": int(len(target)), "moving": int(moving.sum())}
    return out


def _tie_order(n: int) -> np.ndarray:
    return np.random.default_rng(TIE_ORDER_SEED).random(n)


def cell_distances(grid: tuple[int, int]) -> np.ndarray:
    """Euclidean distances [N, N] between the cells of a row-major grid, in cells."""
    rows, cols = grid
    yx = np.stack(np.divmod(np.arange(rows * cols), cols), -1).astype(np.float64)
    return np.linalg.norm(yx[:, None] - yx[None], axis=-1)


def own_cell_logits(cells: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """Scores [M, N] of the position-only predictor that assumes nothing moves."""
    d = cell_distances(grid)
    return -d[cells] + 1e-6 * _tie_order(len(d))


def prior_logits(train: ProbeSet, cells: np.ndarray, n: int) -> np.ndarray:
    """Scores [M, N] of the train-set mean target of each source cell (log of the mixed distribution)."""
    total = np.zeros((n, n))
    np.add.at(total, train.cell, train.target)
    count = np.bincount(train.cell, minlength=n).astype(np.float64)
    prior = np.where(count[:, None] > 0, total / np.maximum(count, 1.0)[:, None], 1.0 / n)
    p = (1.0 - PRIOR_UNIFORM) * prior + PRIOR_UNIFORM / n
    return np.log(p[cells]) + 1e-9 * _tie_order(n)


def chance(target: np.ndarray, moving: np.ndarray, ks: tuple[int, ...] = (1, 5, 10)) -> dict[str, Any]:
    """Exact scores of a uniform predictor (all sources and moving ones)."""
    n = target.shape[1]

    def one(t: np.ndarray) -> dict[str, float]:
        with np.errstate(divide="ignore", invalid="ignore"):
            ent = -np.where(t > 0, t * np.log(np.where(t > 0, t, 1.0)), 0.0).sum(1)
        out = {"kl": float(np.log(n) - ent.mean()), "ce": float(np.log(n)), "rank": (n + 1) / 2}
        out.update({f"top{k}": min(k, n) / n for k in ks})
        return out

    res: dict[str, Any] = one(target)
    res["moving"] = one(target[moving]) if moving.any() else None
    res["sources"] = {"all": int(len(target)), "moving": int(moving.sum())}
    return res


def position_baselines(train: ProbeSet, val: ProbeSet, grid: tuple[int, int]) -> dict[str, Any]:
    """The position-only and chance rows for one probe kind."""
    n = grid[0] * grid[1]
    return {"position_own": scored(val.target, own_cell_logits(val.cell, grid), val.moving),
            "position_prior": scored(val.target, prior_logits(train, val.cell, n), val.moving),
            "chance": chance(val.target, val.moving)}


def untrained_policy(policy: Any) -> tuple[Any, int]:
    """The checkpoint's WAM at initialisation, and the seed it was drawn with.

    Same backbone and model configuration; the weights are drawn as the
    trainer draws them (``torch.manual_seed(train.seed)`` right before the
    model is built) and nothing is trained. Everything else (normalisation,
    camera, instruction embedding) is the checkpoint's.
    """
    import torch

    from wam4d.models import BACKBONES
    from wam4d.models.checkpoint import load_checkpoint
    from wam4d.models.policy import Policy

    state = load_checkpoint(policy.path, map_location="cpu")
    seed = int(state["config"]["seed"])
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = BACKBONES.get(policy.meta.get("backbone", "wam_dit"))("default", **dataclasses.asdict(policy.cfg))
    weights = model.state_dict()
    untrained = digest({"untrained_from": policy.sha256, "seed": seed})  # not the checkpoint's bytes
    return Policy({**state, "model": weights, "ema": weights}, policy.path, str(policy.device),
                  untrained), seed
