"""The Trace Anything network: a per-frame ViT encoder and a joint multi-frame decoder.

Module and parameter names follow the released checkpoint (``trace_anything.pt``)
so that its state dict loads without renaming:

* ``encoder.patch_embed.proj`` — 16x16 patch convolution on RGB (trained on [-1, 1]);
* ``encoder.enc_blocks.N`` — pre-norm ViT blocks (``norm1, attn.qkv, attn.proj,
  norm2, mlp.fc1, mlp.fc2``) with 2D rotary position embedding (base 100) on
  queries and keys, one frame at a time;
* ``encoder.enc_norm``, then ``decoder.decoder_embed`` (linear), a fixed
  sin/cos time table added per frame, ``decoder.dec_blocks.N`` attending over
  the tokens of every frame of the clip jointly, and ``decoder.dec_norm``.

The decoder's attention scale is the eval-mode one of the released model:
``head_dim ** -0.5 * sqrt(ln 137 / ln 20)`` (it sharpens attention for the
longer token sequences seen at inference). The prediction heads are not part of
this module: the features 4D-WAM aligns to are the output of ``dec_norm``.

Precision: :meth:`TraceAnythingNet.set_attention_dtype` (bf16) runs only the
attention product ``softmax(q k^T) v`` of every block under autocast, as the
released inference does; weights, linears, norms and the residual stream stay
fp32, and the product is cast back to fp32 before the output projection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

# Eval-mode multiplier of the decoder's attention scale in the released model.
EVAL_ATTENTION_FACTOR = math.sqrt(math.log(137) / math.log(20))


@dataclass(frozen=True)
class ArchSpec:
    """Sizes of one network variant (encoder and decoder share the width)."""

    dim: int
    heads: int
    enc_depth: int
    dec_depth: int
    mlp_ratio: int = 4
    patch: int = 16
    rope_base: float = 100.0
    time_steps: int = 1000

    @property
    def head_dim(self) -> int:
        return self.dim // self.heads


PRESETS: dict[str, ArchSpec] = {
    # The released model: ViT-L/16 encoder and a 24-block ViT-L decoder.
    "full": ArchSpec(dim=1024, heads=16, enc_depth=24, dec_depth=24),
    # Same structure at ViT-S width and half the depth (about 1/12 of the released
    # compute per token): CPU cost studies with random init (no weights exist for it).
    "small": ArchSpec(dim=384, heads=6, enc_depth=12, dec_depth=12),
    # Same structure, small enough for CPU tests.
    "tiny": ArchSpec(dim=64, heads=4, enc_depth=2, dec_depth=2),
}


# ----------------------------------------------------------------------------
# Position and time encodings
# ----------------------------------------------------------------------------

def rope_angles(positions: torch.Tensor, half_dim: int, base: float) -> tuple[torch.Tensor, torch.Tensor]:
    """cos/sin tables ``[N, half_dim]`` for 1D positions ``[N]`` (float32).

    Frequency ``k`` (of ``half_dim / 2``) is ``base ** (-2k / half_dim)``; the
    table repeats the angles twice so that it pairs channel ``k`` with channel
    ``k + half_dim / 2`` (the "rotate half" convention).
    """
    inv_freq = 1.0 / base ** (torch.arange(0, half_dim, 2, device=positions.device,
                                           dtype=torch.float32) / half_dim)
    angles = positions.to(torch.float32)[:, None] * inv_freq[None, :]
    angles = torch.cat([angles, angles], dim=-1)
    return angles.cos(), angles.sin()


def _rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    first, second = x.chunk(2, dim=-1)
    return x * cos + torch.cat([-second, first], dim=-1) * sin


def apply_rope_2d(x: torch.Tensor, pos: torch.Tensor, base: float) -> torch.Tensor:
    """Rotate ``x [B, heads, N, head_dim]`` by 2D token positions ``pos [N, 2]`` (row, col).

    The first half of each head's channels is rotated by the row, the second
    half by the column.
    """
    half = x.shape[-1] // 2
    rows, cols = x[..., :half], x[..., half:]
    cos_r, sin_r = (t.to(x.dtype) for t in rope_angles(pos[:, 0], half, base))
    cos_c, sin_c = (t.to(x.dtype) for t in rope_angles(pos[:, 1], half, base))
    return torch.cat([_rotate(rows, cos_r, sin_r), _rotate(cols, cos_c, sin_c)], dim=-1)


def grid_positions(rows: int, cols: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """Row-major (row, col) positions ``[rows * cols, 2]`` of a token grid."""
    r = torch.arange(rows, device=device).repeat_interleave(cols)
    c = torch.arange(cols, device=device).repeat(rows)
    return torch.stack([r, c], dim=-1)


@lru_cache(maxsize=8)
def _sincos_table_np(steps: int, dim: int) -> np.ndarray:
    omega = 1.0 / 10000.0 ** (np.arange(dim // 2, dtype=np.float64) / (dim / 2.0))
    angles = np.arange(steps, dtype=np.float64)[:, None] * omega[None, :]
    return np.concatenate([np.sin(angles), np.cos(angles)], axis=1).astype(np.float32)


def time_table(steps: int, dim: int) -> torch.Tensor:
    """Fixed time embedding ``[steps, dim]``: row p = (sin(p w_j), cos(p w_j)), w_j = 10000^(-2j/dim)."""
    return torch.from_numpy(_sincos_table_np(steps, dim))


def time_indices(num_frames: int, steps: int = 1000,
                 times: np.ndarray | torch.Tensor | None = None) -> torch.Tensor:
    """Row of the time table for each frame: ``floor(t * (steps - 1))``.

    ``t`` is ``times`` (the clip policy's clip times) or ``i / (T - 1)``; it is
    rounded to float32 and multiplied in float32, as in the released pipeline
    (which reads ``t`` from each view's ``time_step``); a single frame gets t = 0.
    """
    if times is None:
        denom = max(num_frames - 1, 1)
        times = np.arange(num_frames, dtype=np.float64) / denom
    t = torch.as_tensor(times).to(torch.float32).cpu()
    if t.shape != (num_frames,) or bool((t < 0).any() | (t > 1).any()):
        raise ValueError(f"clip times must be {num_frames} values in [0, 1], got {t.tolist()[:4]}...")
    return (t * (steps - 1)).long()


# ----------------------------------------------------------------------------
# Transformer blocks
# ----------------------------------------------------------------------------

class Attention(nn.Module):
    """Multi-head self-attention (PyTorch SDPA), optional 2D RoPE on q and k."""

    def __init__(self, dim: int, heads: int, scale: float, rope_base: float | None):
        super().__init__()
        self.heads = heads
        self.scale = scale
        self.rope_base = rope_base
        self.attention_dtype: torch.dtype | None = None  # autocast dtype of the q k v product
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None,
                mask: torch.Tensor | None = None) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        if self.rope_base is not None:
            if pos is None:
                raise ValueError("this attention layer uses RoPE and needs token positions")
            q = apply_rope_2d(q, pos, self.rope_base)
            k = apply_rope_2d(k, pos, self.rope_base)
        if self.attention_dtype is None:
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=self.scale)
        else:
            with torch.autocast(device_type=x.device.type, dtype=self.attention_dtype):
                out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=self.scale)
            out = out.to(x.dtype)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    """Two linear layers with exact GELU."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block (LayerNorm eps 1e-5)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int, scale: float,
                 rope_base: float | None):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, scale, rope_base)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, dim * mlp_ratio)

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None,
                mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), pos, mask)
        return x + self.mlp(self.norm2(x))


class PatchEmbed(nn.Module):
    """Non-overlapping patch convolution: ``[B, 3, H, W] -> [B, (H/p)(W/p), dim]``, row-major."""

    def __init__(self, dim: int, patch: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.proj(images).flatten(2).transpose(1, 2)


class Encoder(nn.Module):
    """Per-frame ViT with 2D RoPE (standard attention scale) and a final LayerNorm (eps 1e-6)."""

    def __init__(self, spec: ArchSpec):
        super().__init__()
        self.patch = spec.patch
        self.patch_embed = PatchEmbed(spec.dim, spec.patch)
        scale = spec.head_dim ** -0.5
        self.enc_blocks = nn.ModuleList(
            Block(spec.dim, spec.heads, spec.mlp_ratio, scale, spec.rope_base)
            for _ in range(spec.enc_depth))
        self.enc_norm = nn.LayerNorm(spec.dim, eps=1e-6)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``[B, 3, H, W]`` RGB -> tokens ``[B, (H/16)(W/16), dim]``; frames are independent."""
        rows, cols = images.shape[-2] // self.patch, images.shape[-1] // self.patch
        pos = grid_positions(rows, cols, images.device)
        x = self.patch_embed(images)
        for block in self.enc_blocks:
            x = block(x, pos)
        return self.enc_norm(x)


class Decoder(nn.Module):
    """Joint attention over all frames' tokens, with the per-frame time embedding added once."""

    def __init__(self, spec: ArchSpec):
        super().__init__()
        self.time_steps = spec.time_steps
        self.decoder_embed = nn.Linear(spec.dim, spec.dim)
        scale = spec.head_dim ** -0.5 * EVAL_ATTENTION_FACTOR
        self.dec_blocks = nn.ModuleList(
            Block(spec.dim, spec.heads, spec.mlp_ratio, scale, None)
            for _ in range(spec.dec_depth))
        self.dec_norm = nn.LayerNorm(spec.dim, eps=1e-6)

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor | None = None,
                times: np.ndarray | torch.Tensor | None = None) -> torch.Tensor:
        """Encoder tokens ``[T, N, C]`` of one clip -> features ``[T, N, C]``.

        ``times`` are the frames' clip times (default ``i / (T - 1)``).
        ``mask`` (optional, ``[T*N, T*N]`` bool, True = may attend) restricts
        attention; the teacher never sets it (it exists to test the joint path).
        """
        frames, n, c = tokens.shape
        x = self.decoder_embed(tokens)
        table = time_table(self.time_steps, x.shape[-1]).to(x.device)
        rows = time_indices(frames, self.time_steps, times).to(x.device)
        # In place: under bf16 autocast the sum is rounded once to x's dtype.
        x.add_(table[rows][:, None, :])
        x = x.reshape(1, frames * n, c)
        for block in self.dec_blocks:
            x = block(x, None, mask)
        return self.dec_norm(x).reshape(frames, n, c)


class TraceAnythingNet(nn.Module):
    """Encoder + decoder of Trace Anything (no prediction heads)."""

    def __init__(self, spec: ArchSpec):
        super().__init__()
        self.spec = spec
        self.encoder = Encoder(spec)
        self.decoder = Decoder(spec)

    def encode_frames(self, images: torch.Tensor, batch: int) -> torch.Tensor:
        """Run the encoder ``batch`` frames at a time (the result does not depend on ``batch``)."""
        return torch.cat([self.encoder(chunk) for chunk in images.split(batch)], dim=0)

    def forward(self, images: torch.Tensor, encoder_batch: int = 16,
                mask: torch.Tensor | None = None,
                times: np.ndarray | torch.Tensor | None = None) -> torch.Tensor:
        """One clip ``[T, 3, H, W]`` -> decoder features ``[T, (H/16)(W/16), dim]``
        (``times``: the frames' clip times, default ``i / (T - 1)``)."""
        return self.decoder(self.encode_frames(images, encoder_batch), mask, times)

    def set_attention_dtype(self, dtype: torch.dtype | None) -> TraceAnythingNet:
        """Run every block's attention product under autocast to ``dtype`` (None: as the
        inputs are); nothing else changes precision."""
        for module in self.modules():
            if isinstance(module, Attention):
                module.attention_dtype = dtype
        return self


def init_random(net: TraceAnythingNet, seed: int) -> TraceAnythingNet:
    """Seeded initialisation (Xavier-uniform linears and patch conv, zero biases, unit norms).

    Uses a private RNG, so the global torch seed is neither read nor changed.
    """
    gen = torch.Generator(device="cpu").manual_seed(seed)
    with torch.no_grad():
        for module in net.modules():
            if isinstance(module, nn.Linear | nn.Conv2d):
                w = module.weight
                fan_out, fan_in = w.shape[0], w[0].numel()
                bound = math.sqrt(6.0 / (fan_in + fan_out))
                w.copy_(torch.rand(w.shape, generator=gen) * (2 * bound) - bound)
                if module.bias is not None:
                    module.bias.zero_()
            elif isinstance(module, nn.LayerNorm):
                module.weight.fill_(1.0)
                module.bias.zero_()
    return net


def build_net(spec: ArchSpec, device: torch.device | str = "meta") -> TraceAnythingNet:
    """The network with uninitialised storage on ``device`` (``meta``: shapes only, no memory)."""
    with torch.device("meta"):
        net = TraceAnythingNet(spec)
    if str(device) != "meta":
        net = net.to_empty(device=device)
    return net


def block_diagonal_mask(frames: int, tokens_per_frame: int) -> torch.Tensor:
    """``[T*N, T*N]`` bool mask letting each token attend only within its own frame."""
    frame_of = torch.arange(frames).repeat_interleave(tokens_per_frame)
    return frame_of[:, None] == frame_of[None, :]
