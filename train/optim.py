"""A run's optimiser and its learning-rate schedule (``train.lr``, ``train.weight_decay``,
``train.betas``, ``train.warmup_frac``, ``train.min_lr_frac`` over ``train.steps``)."""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn


def lr_factor(step: int, total: int, warmup_frac: float, min_frac: float) -> float:
    """Linear warm-up to 1, then cosine down to ``min_frac`` at ``total``."""
    warm = max(1, int(round(warmup_frac * total))) if warmup_frac > 0 else 0
    if step < warm:
        return (step + 1) / warm
    progress = min(1.0, (step - warm) / max(1, total - warm))
    return min_frac + (1 - min_frac) * 0.5 * (1 + math.cos(math.pi * progress))


def optimiser(params: list[nn.Parameter], cfg: Any) -> tuple[torch.optim.Optimizer,
                                                            torch.optim.lr_scheduler.LambdaLR]:
    """AdamW over the trainable ``params`` (weight decay on matrices only) and its schedule,
    :func:`lr_factor` of the step; ``cfg``: the train section."""
    decay = [x for x in params if x.ndim >= 2]
    no_decay = [x for x in params if x.ndim < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}],
                            lr=cfg.lr, betas=tuple(cfg.betas), fused=True)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_factor(s, cfg.steps, cfg.warmup_frac, cfg.min_lr_frac))
    return opt, sched


__all__ = ["lr_factor", "optimiser"]
