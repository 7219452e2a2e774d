"""The arithmetic floor of cached/baseline: what the alignment adds to a step's multiply-adds.

A cached step does everything a baseline step does, plus the projectors P_h
(forward and backward) and P_z (frozen: forward only) and the losses' matrix
products. Their share of the step's multiply-adds is a cost no implementation
avoids at that model size: about 0.3 % at the ``base`` preset, where the
projectors are small beside the blocks, and about 4 % at ``default``
(``results/bench_cost/README.md`` derives both by hand). It is counted here
on one real training step of each mode with torch's ``FlopCounterMode``
(matrix products and attention, forward and backward), so it follows the
model, the batch and the projector widths of the run measured, for every
backbone, rather than a table per preset.
"""

from __future__ import annotations

from typing import Any


def _cpu_attention_counts() -> dict[Any, Any]:
    """FlopCounterMode's attention formulas for the CPU kernels it does not list (PyTorch 2.10
    counts the CUDA flash / efficient / cuDNN kernels but not ``..._for_cpu``)."""
    import torch
    from torch.utils import flop_counter as fc

    aten = torch.ops.aten

    def forward(query: Any, key: Any, value: Any, *_: Any, **__: Any) -> int:
        return fc.sdpa_flop_count(query, key, value)

    def backward(grad_out: Any, query: Any, key: Any, value: Any, *_: Any, **__: Any) -> int:
        return fc.sdpa_backward_flop_count(grad_out, query, key, value)

    ops = {"_scaled_dot_product_flash_attention_for_cpu": forward,
           "_scaled_dot_product_flash_attention_for_cpu_backward": backward}
    return {getattr(aten, name): fn for name, fn in ops.items() if hasattr(aten, name)}


def step_macs(trainer: Any) -> float:
    """Multiply-adds of one training step of ``trainer`` (a real step: it advances the run)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False, custom_mapping=_cpu_attention_counts()) as counter:
        trainer.step()
    return counter.get_total_flops() / 2


def floor(macs: dict[str, float]) -> dict[str, float] | None:
    """The cached mode's extra share of a step's multiply-adds (None without both modes)."""
    if not {"baseline", "cached"} <= set(macs) or macs["baseline"] <= 0:
        return None
    base, cached = macs["baseline"], macs["cached"]
    return {"baseline_macs": base, "cached_macs": cached, "floor": cached / base - 1}
