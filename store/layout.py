"""Where each array of a feature cache lies and how it is chunked (shared by writer and readers)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wam4d.store.shards import STORAGE_DTYPE, shard_path

SCHEMA = 1
ROOT_ATTR = "wam4d_cache"
MARKER_ATTR = "wam4d_done"
VIEWS_GROUP = "views"
DONE_GROUP = "done"
DTYPES = ("float16", "bfloat16", "float32")


@dataclass(frozen=True)
class ArraySpec:
    """One on-disk array [episodes, max_frames, *frame_shape] with one shard per episode."""

    key: str  # path inside the group, e.g. "views/observation.images.corner3/features"
    dtype: str  # logical dtype: float16 | bfloat16 | float32 | int64 | int32
    frame_shape: tuple[int, ...]
    chunk_frames: int
    shard_frames: int
    fill: float | int

    @property
    def storage_dtype(self) -> np.dtype:
        if self.dtype in STORAGE_DTYPE:
            return STORAGE_DTYPE[self.dtype]
        return np.dtype(self.dtype).newbyteorder("<")

    @property
    def frame_bytes(self) -> int:
        return int(math.prod(self.frame_shape)) * self.storage_dtype.itemsize

    def directory(self, root: Path) -> Path:
        return root.joinpath(*self.key.split("/"))

    def shard(self, root: Path, episode: int) -> Path:
        return shard_path(self.directory(root), episode, 2 + len(self.frame_shape))

    def to_dict(self) -> dict[str, Any]:
        return {"dtype": self.dtype, "frame_shape": list(self.frame_shape),
                "chunk_frames": self.chunk_frames, "shard_frames": self.shard_frames, "fill": self.fill}

    @classmethod
    def from_dict(cls, key: str, d: dict[str, Any]) -> ArraySpec:
        return cls(key=key, dtype=d["dtype"], frame_shape=tuple(d["frame_shape"]),
                   chunk_frames=int(d["chunk_frames"]), shard_frames=int(d["shard_frames"]),
                   fill=d["fill"])


def feature_key(view: str, feature: str) -> str:
    return f"{VIEWS_GROUP}/{view}/{feature}"


def chunk_frames_for(frame_bytes: int, max_frames: int, chunk_mib: float) -> int:
    """Frames per inner chunk so that a chunk holds about ``chunk_mib`` MiB (at least one frame)."""
    target = max(1, round(chunk_mib * 2**20 / max(frame_bytes, 1)))
    return int(min(max_frames, target))


def plan_arrays(views: dict[str, dict[str, int]], grids: dict[str, tuple[int, int]],
                max_frames: int, dtype: str, chunk_mib: float) -> dict[str, ArraySpec]:
    """One array per (view, feature); frame and clip ids live in the done markers."""
    specs = {}
    for view, feats in views.items():
        rows, cols = grids[view]
        for name, dim in feats.items():
            frame_bytes = rows * cols * dim * STORAGE_DTYPE[dtype].itemsize
            chunk = chunk_frames_for(frame_bytes, max_frames, chunk_mib)
            shard = math.ceil(max_frames / chunk) * chunk
            key = feature_key(view, name)
            specs[key] = ArraySpec(key, dtype, (rows * cols, int(dim)), chunk, shard, 0)
    return specs


def check_name(kind: str, name: str) -> None:
    """Names become directories: refuse empty, '/', '.', '..' and zarr's reserved '__' prefix."""
    if not isinstance(name, str) or not name or "/" in name or name in (".", "..") or name.startswith("__"):
        raise ValueError(f"{kind} name {name!r} cannot be used as a zarr node name "
                         "(empty, contains '/', is '.'/'..' or starts with '__')")
