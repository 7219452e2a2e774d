"""Two small autograd functions behind L_motion, with hand-written backward passes.

At the embedded default the alignment losses run over every video token of
the batch (64 x 3 x 64 tokens of width 128) beside a model of only 2.4 M
parameters, so their elementwise passes are a visible part of a step. PyTorch
differentiates ``x / max(||x||, eps)`` and ``(a . b) / (||a|| c + eps)`` through
generic division and norm rules, about ten passes over the tensor each way;
the closed forms below take four. Values are the same expressions as the
plain code (``F.normalize`` and the cosine of eq. 5); gradients agree to
rounding (``tests/test_train_align.py`` checks both against autograd, and
``torch.autograd.gradcheck`` in float64).

* :func:`unit_rows` -- ``x / max(||x||, eps)`` over the last dimension, the
  same as ``F.normalize(x, dim=-1, eps=eps)``.
* :func:`cosine_to_fixed` -- ``(a . b) / (||a|| ||b|| + eps)`` per row, for a
  ``b`` that needs no gradient (the teacher's side): only ``a`` is
  differentiated.
"""

from __future__ import annotations

from typing import Any

import torch


class _UnitRows(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, eps: float) -> torch.Tensor:
        norm = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
        scale = norm.clamp_min(eps)
        u = x / scale
        ctx.save_for_backward(u, scale, norm > eps)
        return u

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        u, scale, moving_norm = ctx.saved_tensors
        # d(x / ||x||) = (g - u (u . g)) / ||x||; below eps the scale is a constant: g / eps
        along = torch.linalg.vecdot(u, grad, dim=-1).unsqueeze(-1) * moving_norm
        return (grad - u * along) / scale, None


class _CosineToFixed(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, a: torch.Tensor, b: torch.Tensor, b_norm: torch.Tensor,
                eps: float) -> torch.Tensor:
        dot = torch.linalg.vecdot(a, b, dim=-1)
        a_norm = torch.linalg.vector_norm(a, dim=-1)
        denom = a_norm * b_norm + eps
        ctx.save_for_backward(a, b, dot, a_norm, b_norm, denom)
        return dot / denom

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None, None, None]:
        a, b, dot, a_norm, b_norm, denom = ctx.saved_tensors
        # d cos / d a = b / denom - dot * ||b|| / denom^2 * a / ||a||  (0 for the second term at a = 0,
        # as autograd's norm rule gives)
        along_b = grad / denom
        along_a = torch.where(a_norm > 0, grad * dot * b_norm / (denom * denom * a_norm.clamp_min(1e-30)),
                              torch.zeros_like(a_norm))
        return along_b.unsqueeze(-1) * b - along_a.unsqueeze(-1) * a, None, None, None


def unit_rows(x: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """``x / max(||x||, eps)`` over the last dimension (``F.normalize``), with a 4-pass backward."""
    return _UnitRows.apply(x, eps)


def cosine_to_fixed(a: torch.Tensor, b: torch.Tensor, eps: float) -> torch.Tensor:
    """Per-row ``(a . b) / (||a|| ||b|| + eps)``; ``b`` is held fixed (no gradient flows to it)."""
    b = b.detach()
    return _CosineToFixed.apply(a, b, torch.linalg.vector_norm(b, dim=-1), eps)
