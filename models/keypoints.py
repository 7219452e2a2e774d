"""A spatial-softmax keypoint encoder: the current frame as one token of image coordinates.

A transformer over linear patch tokens carries no position in its values (rotary positions act
only on attention scores), so the action tokens must find *where* an object is through
attention alone; with few demonstrations a policy often settles on the demonstrations' mean
reach instead and never reads the scene. This encoder gives the action tokens the position
directly: a small convolution stack makes ``keypoints`` heat maps, and each map's softmax-
weighted mean pixel coordinate (x, y in [-1, 1]) becomes a feature, as in visuomotor policy
learning's spatial softmax. The ``2 * keypoints`` coordinates are projected to one token that
joins the task and state tokens.
"""

from __future__ import annotations

import torch
from torch import nn


def spatial_softmax(maps: torch.Tensor) -> torch.Tensor:
    """Maps [B, K, H, W] -> [B, K, 2]: the softmax-weighted mean (x, y) of each map, with the
    pixel centres spread evenly over [-1, 1] (x left to right, y top to bottom)."""
    b, k, h, w = maps.shape
    weights = maps.flatten(2).softmax(-1).view(b, k, h, w)
    ys = torch.linspace(-1.0, 1.0, h, dtype=maps.dtype, device=maps.device)
    xs = torch.linspace(-1.0, 1.0, w, dtype=maps.dtype, device=maps.device)
    return torch.stack([(weights.sum(2) * xs).sum(-1), (weights.sum(3) * ys).sum(-1)], dim=-1)


class KeypointEncoder(nn.Module):
    """Frames [B, C, H, W] (normalised) -> one token [B, width] of keypoint coordinates."""

    def __init__(self, channels: int, width: int, keypoints: int = 32, hidden: int = 32):
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(channels, hidden, 5, stride=2, padding=2), nn.GELU(),
            nn.Conv2d(hidden, hidden, 3, padding=1), nn.GELU(),
            nn.Conv2d(hidden, keypoints, 1))
        self.proj = nn.Linear(2 * keypoints, width)

    def coordinates(self, frames: torch.Tensor) -> torch.Tensor:
        """[B, C, H, W] -> [B, keypoints, 2]: each map's expected (x, y), in [-1, 1]."""
        return spatial_softmax(self.convs(frames))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.proj(self.coordinates(frames).flatten(1))
