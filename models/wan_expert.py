"""The shared-attention action expert of ``wan`` (``action_head.kind: shared_attention``).

A FastWAM-like mixture-of-transformers action branch: one expert layer per Wan
block, with its own weights, whose action tokens attend jointly to their own
keys and values and to the video tokens' keys and values *of that Wan block*
(after Wan's ``norm_k`` and its 3-D RoPE), with Wan's heads and head width.
The video tokens do not attend to the action tokens (a block mask), so Wan's
forward is diffusers' own, unchanged: the pretrained weights compute what they
learnt, the alignment hook sees the same block outputs, and the expert runs
after the transformer on what :class:`KVTap` kept of every block.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from wam4d.models.wam_dit import timestep_embedding


def rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Wan's rotary embedding on ``x`` [B, S, H, D] with its tables [1, S, 1, D]: each pair of
    channels (2i, 2i+1) rotated by the angle whose cosine / sine sit at 2i / 2i+1."""
    x1, x2 = x.unflatten(-1, (-1, 2)).unbind(-1)
    c, s = cos[..., 0::2], sin[..., 1::2]
    return torch.stack([x1 * c - x2 * s, x1 * s + x2 * c], dim=-1).flatten(-2).type_as(x)


class KVTap:
    """Forward hooks that keep, for every Wan block, the video tokens' self-attention keys
    (after ``norm_k``, rotated) and values [B, S, H, D] of the current forward pass.

    The hooks are bound methods and find their block through a module-keyed map, so that a
    deep copy of the model (its EMA) fills its own copy of the tap."""

    def __init__(self, transformer: nn.Module):
        self.heads = int(transformer.config.num_attention_heads)
        self.keys: dict[int, torch.Tensor] = {}
        self.values: dict[int, torch.Tensor] = {}
        self.rope: tuple[torch.Tensor, torch.Tensor] | None = None
        self.where: dict[nn.Module, tuple[str, int]] = {}
        transformer.rope.register_forward_hook(self._keep_rope)
        for j, block in enumerate(transformer.blocks):
            for kind, module in (("k", block.attn1.norm_k), ("v", block.attn1.to_v)):
                self.where[module] = (kind, j)
                module.register_forward_hook(self._keep)

    def _keep_rope(self, _m: nn.Module, _i: Any, out: tuple[torch.Tensor, torch.Tensor]) -> None:
        self.rope = out

    def _keep(self, module: nn.Module, _i: Any, out: torch.Tensor) -> None:
        kind, j = self.where[module]
        (self.keys if kind == "k" else self.values)[j] = out

    def pop(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """[(keys, values)] of every block, in order; cleared for the next forward pass."""
        if self.rope is None or len(self.keys) != len(self.values) or not self.keys:
            raise RuntimeError("the Wan transformer ran no block since the last pop")
        cos, sin = self.rope
        out = []
        for j in sorted(self.keys):
            k = self.keys[j].unflatten(2, (self.heads, -1))
            v = self.values[j].unflatten(2, (self.heads, -1))
            out.append((rotate(k, cos, sin), v))
        self.keys, self.values, self.rope = {}, {}, None
        return out


class ExpertLayer(nn.Module):
    """Pre-norm layer with adaLN modulation: joint attention over [video keys/values, own],
    then an MLP; the gates start at zero, so a new expert starts as its input."""

    def __init__(self, width: int, heads: int, head_dim: int, eps: float = 1e-6):
        super().__init__()
        inner = heads * head_dim
        self.heads = heads
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=eps)
        self.qkv = nn.Linear(width, 3 * inner)
        self.norm_q = nn.RMSNorm(inner, eps=eps)
        self.norm_k = nn.RMSNorm(inner, eps=eps)
        self.proj = nn.Linear(inner, width)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=eps)
        self.mlp = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width))
        self.modulation = nn.Linear(width, 6 * width)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor, k_video: torch.Tensor,
                v_video: torch.Tensor) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.modulation(F.silu(c))[:, None].chunk(6, -1)
        h = self.norm1(x) * (1 + scale1) + shift1
        q, k, v = self.qkv(h).chunk(3, dim=-1)
        q, k = self.norm_q(q), self.norm_k(k)
        q, k, v = (t.unflatten(2, (self.heads, -1)) for t in (q, k, v))
        keys = torch.cat([k_video.to(k.dtype), k], dim=1).transpose(1, 2)
        values = torch.cat([v_video.to(v.dtype), v], dim=1).transpose(1, 2)
        att = F.scaled_dot_product_attention(q.transpose(1, 2), keys, values)
        x = x + gate1 * self.proj(att.transpose(1, 2).flatten(2))
        return x + gate2 * self.mlp(self.norm2(x) * (1 + scale2) + shift2)


class SharedAttentionExpert(nn.Module):
    """[state token, action tokens] through one :class:`ExpertLayer` per Wan block; the
    condition is the action flow time's embedding plus the instruction; velocity out
    (zero-initialised)."""

    def __init__(self, depth: int, heads: int, head_dim: int, width: int, text_dim: int,
                 state_dim: int, action_dim: int, chunk: int):
        super().__init__()
        self.width = width
        self.action_in = nn.Linear(action_dim, width)
        self.state_in = nn.Linear(state_dim, width)
        self.text_in = nn.Linear(text_dim, width)
        self.time_mlp = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))
        self.pos = nn.Parameter(torch.randn(1 + chunk, width) * 0.02)
        self.layers = nn.ModuleList(ExpertLayer(width, heads, head_dim) for _ in range(depth))
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, action_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, actions_t: torch.Tensor, state: torch.Tensor, text: torch.Tensor,
                t: torch.Tensor, kv: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        c = self.time_mlp(timestep_embedding(t, self.width).to(actions_t.dtype)) + self.text_in(text)
        x = torch.cat([self.state_in(state)[:, None], self.action_in(actions_t)], dim=1) + self.pos
        for layer, (k, v) in zip(self.layers, kv, strict=True):
            x = layer(x, c, k, v)
        return self.out(self.norm(x)[:, 1:])
