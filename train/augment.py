"""Training-window augmentations: random image shifts (DrQ's shift, Diffusion Policy's crop)
and state dropout.

Every window of a batch is translated by its own whole-pixel offset of at most ``pad``
pixels in each direction, edges replicated; the current and the future frames of a window
move together, so the video target stays the same motion. A cached teacher's tokens of the
window are translated by the same fraction of the image (bilinear on the teacher's grid,
edges replicated), so alignment keeps matching each WAM token with the teacher token of
the same image region. Online teachers see the shifted frames themselves. The offsets come
from a generator seeded by (seed, step, micro-batch, rank): a run and its resume shift alike.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def draw_offsets(batch: int, pad: int, generator: torch.Generator) -> torch.Tensor:
    """Pixel offsets [B, 2] (x, y) in ``[-pad, pad]``: the content of window b moves by them."""
    return torch.randint(-pad, pad + 1, (batch, 2), generator=generator)


def shift_frames(frames: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Frames [B, F, C, H, W] (any dtype) with window b's content moved by ``offsets[b]`` pixels."""
    b, f, c, h, w = frames.shape
    pad = int(offsets.abs().max()) if offsets.numel() else 0
    if pad == 0:
        return frames
    padded = F.pad(frames.reshape(b, f * c, h, w).float(), (pad, pad, pad, pad), mode="replicate")
    out = torch.empty((b, f * c, h, w), dtype=padded.dtype, device=frames.device)
    for i, (dx, dy) in enumerate(offsets.tolist()):
        out[i] = padded[i, :, pad - dy: pad - dy + h, pad - dx: pad - dx + w]
    return out.to(frames.dtype).reshape(b, f, c, h, w)


def shift_tokens(tokens: torch.Tensor, offsets: torch.Tensor, grid: tuple[int, int],
                 image_hw: tuple[int, int]) -> torch.Tensor:
    """Teacher tokens [B, F, rows*cols, D] on ``grid`` moved like frames of ``image_hw``."""
    b, f, n, d = tokens.shape
    rows, cols = grid
    if n != rows * cols:
        raise ValueError(f"teacher tokens have {n} per frame, not the {rows}x{cols} grid")
    h, w = image_hw
    x = tokens.float().permute(0, 1, 3, 2).reshape(b, f * d, rows, cols)
    # the output at normalised position p reads the input at p - shift (align_corners=False)
    shift = torch.stack([2.0 * offsets[:, 0].float() / w, 2.0 * offsets[:, 1].float() / h], dim=1)
    theta = torch.zeros(b, 2, 3, dtype=x.dtype, device=x.device)
    theta[:, 0, 0] = theta[:, 1, 1] = 1.0
    theta[:, :, 2] = -shift.to(x.device)
    where = F.affine_grid(theta, [b, f * d, rows, cols], align_corners=False)
    moved = F.grid_sample(x, where, mode="bilinear", padding_mode="border", align_corners=False)
    return moved.reshape(b, f, d, n).permute(0, 1, 3, 2).to(tokens.dtype)


def random_shift(batch: dict[str, torch.Tensor], pad: int, generator: torch.Generator,
                 teacher_grid: tuple[int, int] | None = None) -> dict[str, torch.Tensor]:
    """The batch with its frames (and cached teacher tokens) shifted; ``pad`` 0: unchanged."""
    if pad <= 0:
        return batch
    if "latents" in batch:
        raise ValueError("train.augment_shift moves pixels, but this run trains on pre-encoded "
                         "latents (store.latents); set train.augment_shift=0")
    frames = batch["frames"]
    offsets = draw_offsets(frames.shape[0], pad, generator)
    out = dict(batch, frames=shift_frames(frames, offsets))
    if "teacher" in batch:
        if teacher_grid is None:
            raise ValueError("cached teacher tokens need their grid to be shifted")
        out["teacher"] = shift_tokens(batch["teacher"], offsets, teacher_grid, tuple(frames.shape[-2:]))
    return out


def drop_state(batch: dict[str, torch.Tensor], share: float, generator: torch.Generator
               ) -> dict[str, torch.Tensor]:
    """The batch with the normalised state of about ``share`` of its windows set to 0 (the mean
    state), drawn per window; ``share`` 1: every window's."""
    state = batch["state"]
    keep = torch.rand(state.shape[0], generator=generator) >= share
    return dict(batch, state=state * keep.to(state.device, state.dtype)[:, None])
