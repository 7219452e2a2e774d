"""The ``random`` teacher (tests only): a seeded random projection of each token's pixels.

Deterministic and cheap, it exercises the extraction job, the cache and the
trainer without any trajectory computation. Its features carry no motion
information; never use it for experiments.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wam4d.configtools import field
from wam4d.errors import Wam4dError
from wam4d.extract.teacher import Clip, Teacher


@dataclass(frozen=True)
class RandomConfig:
    patch: int = field(16, min=1, doc="token size in pixels")
    dim: int = field(32, min=1, doc="feature dim")
    seed: int = field(0, min=0, doc="seed of the projection")


class RandomTeacher(Teacher):
    """Per token: flattened pixels in [-0.5, 0.5] times a fixed Gaussian matrix."""

    name = "random"
    Config = RandomConfig

    def grid(self, height: int, width: int) -> tuple[int, int]:
        p = self.config.patch
        if height % p or width % p:
            raise Wam4dError(f"teacher random: frames {height}x{width} are not a multiple of patch {p}")
        return height // p, width // p

    def feature_dims(self) -> dict[str, int]:
        return {"random": self.config.dim}

    def encode(self, clip: Clip) -> dict[str, np.ndarray]:
        f, h, w = clip.frames.shape[:3]
        rows, cols = self.grid(h, w)
        p = self.config.patch
        tokens = clip.frames.reshape(f, rows, p, cols, p, 3).transpose(0, 1, 3, 2, 4, 5)
        tokens = tokens.reshape(f, rows * cols, p * p * 3).astype(np.float32) / 255.0 - 0.5
        proj = np.random.default_rng(self.config.seed).standard_normal((p * p * 3, self.config.dim))
        proj = (proj / np.sqrt(p * p * 3)).astype(np.float32)
        # one 2D product: a stacked (F, N, P) @ (P, D) matmul is far slower in numpy
        return {"random": (tokens.reshape(-1, p * p * 3) @ proj).reshape(f, rows * cols, -1)}
