"""What a model reads, the same in training and at inference: frames resized to the model
size and normalised to [-1, 1], and state and action normalised by the training split's
statistics (:class:`Stats`, recorded in every checkpoint)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

# ------------------------------------------------------------------ frames


def model_hw(frame_hw: tuple[int, int], image_size: int, patch: int) -> tuple[int, int]:
    """Model input (h, w): height ``image_size``, width keeping the aspect ratio, patch multiples."""
    h0, w0 = frame_hw
    w = max(patch, int(round(image_size * w0 / h0 / patch)) * patch)
    return image_size, w


def resize_frames(frames: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """uint8 [..., H, W, 3] -> uint8 [..., h, w, 3] with area interpolation (identity if equal)."""
    if frames.shape[-3:-1] == tuple(hw):
        return np.ascontiguousarray(frames)
    flat = frames.reshape(-1, *frames.shape[-3:])
    out = np.stack([cv2.resize(f, (hw[1], hw[0]), interpolation=cv2.INTER_AREA) for f in flat])
    return out.reshape(*frames.shape[:-3], hw[0], hw[1], 3)


def normalise_frames(frames: torch.Tensor) -> torch.Tensor:
    """uint8 [..., H, W, 3] -> float32 [..., 3, H, W] in [-1, 1]."""
    x = frames.to(torch.float32).movedim(-1, -3)
    return x / 127.5 - 1.0


def preprocess(image: np.ndarray, hw: tuple[int, int]) -> torch.Tensor:
    """The exact frame transform of training: resize to the model size, then normalise."""
    return normalise_frames(torch.from_numpy(resize_frames(np.asarray(image, dtype=np.uint8), hw)))


def to_uint8(frames: torch.Tensor) -> np.ndarray:
    """Inverse of :func:`normalise_frames` (for predicted frames)."""
    x = ((frames.float().clamp(-1, 1) + 1.0) * 127.5).round().to(torch.uint8)
    return x.movedim(-3, -1).cpu().numpy()


# ------------------------------------------------------------ state, action


@dataclass
class Stats:
    """Per-dimension centre and scale of state and action over the training split (mean and std;
    for actions optionally the min-max centre and half-range)."""

    state_mean: np.ndarray
    state_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray

    @classmethod
    def compute(cls, arrays: Any, episodes: list[int], min_std: float = 1e-2,
                action_norm: str = "meanstd") -> Stats:
        """Over ``episodes`` of ``arrays`` (``state[e]``, ``action[e]``: train.data.EpisodeArrays).

        ``action_norm="minmax"`` maps each action dimension's training range onto [-1, 1]: the
        centre and half-range take the places of mean and std, so inference is unchanged."""
        s = np.concatenate([arrays.state[e] for e in episodes]).astype(np.float64)
        a = np.concatenate([arrays.action[e] for e in episodes]).astype(np.float64)
        if action_norm == "minmax":
            lo, hi = a.min(0), a.max(0)
            centre, spread = (hi + lo) / 2, (hi - lo) / 2
        elif action_norm == "meanstd":
            centre, spread = a.mean(0), a.std(0)
        else:
            raise ValueError(f"action_norm: {action_norm!r} is not one of 'meanstd', 'minmax'")
        return cls(s.mean(0).astype(np.float32), np.maximum(s.std(0), min_std).astype(np.float32),
                   centre.astype(np.float32), np.maximum(spread, min_std).astype(np.float32))

    def to_dict(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).tolist() for k in ("state_mean", "state_std", "action_mean", "action_std")}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Stats:
        return cls(**{k: np.asarray(d[k], dtype=np.float32) for k in
                      ("state_mean", "state_std", "action_mean", "action_std")})

    def norm_state(self, s: np.ndarray) -> np.ndarray:
        return ((s - self.state_mean) / self.state_std).astype(np.float32)

    def norm_action(self, a: np.ndarray) -> np.ndarray:
        return ((a - self.action_mean) / self.action_std).astype(np.float32)

    def denorm_action(self, a: np.ndarray) -> np.ndarray:
        return (a * self.action_std + self.action_mean).astype(np.float32)
