"""Where each array of a feature cache lies and how it is chunked (shared by writer and readers)."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wam4d.errors import Wam4dError
from wam4d.store.shards import STORAGE_DTYPE, shard_path

SCHEMA = 1
ROOT_ATTR = "wam4d_cache"
MARKER_ATTR = "wam4d_done"
VIEWS_GROUP = "views"
DONE_GROUP = "done"
DTYPES = ("float16", "bfloat16", "float32")
# What `wam4d extract` records about its run, kept beside the cache's zarr group (zarr-python
# warns about members that are not zarr nodes); caches written before kept them inside.
EXTRACT_CONFIG = "extract_config.yaml"
EXTRACT_SUMMARY = "extract_summary.json"


def beside(cache: str | Path, name: str) -> Path:
    """``<cache>.<name>`` next to the cache folder (``runs/a/cache.extract_summary.json``)."""
    path = Path(os.path.abspath(cache))
    return path.parent / f"{path.name}.{name}"


def record_path(cache: str | Path, name: str) -> Path:
    """Where to read the cache's record ``name``: beside it, or inside a cache written before
    the records moved out."""
    inside = Path(cache) / name
    return inside if inside.is_file() and not beside(cache, name).is_file() else beside(cache, name)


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


def check_layout(path: Path, views: dict[str, dict[str, int]], grids: dict[str, tuple[int, int]],
                 lengths: list[int], dtype: str, chunk_mib: float) -> dict[str, Any]:
    """The layout record of a new cache (dtype, views with grids and dims, episode lengths);
    refuses impossible values naming them."""
    where = f"{path}: cannot create the feature cache"
    if dtype not in DTYPES:
        raise Wam4dError(f"{where}: dtype {dtype!r} is not one of {DTYPES}")
    if not views:
        raise Wam4dError(f"{where}: no views given")
    if not lengths or any(int(n) < 1 for n in lengths):
        raise Wam4dError(f"{where}: episode_lengths must be a non-empty list of positive frame "
                         f"counts, got {list(lengths)[:8]}")
    if not chunk_mib > 0:
        raise Wam4dError(f"{where}: chunk_mib must be positive, got {chunk_mib}")
    out: dict[str, Any] = {}
    for view, feats in views.items():
        try:
            check_name("view", view)
            for name in feats:
                check_name("feature", name)
        except ValueError as err:
            raise Wam4dError(f"{where}: {err}") from None
        if view not in grids or len(tuple(grids[view])) != 2 or min(grids[view]) < 1:
            raise Wam4dError(f"{where}: view {view!r} needs a token grid (rows, cols) in grids")
        if not feats or any(int(d) < 1 for d in feats.values()):
            raise Wam4dError(f"{where}: view {view!r} needs features with positive dims, got {feats}")
        out[view] = {"grid": [int(g) for g in grids[view]],
                     "features": {str(k): int(v) for k, v in feats.items()}}
    return {"dtype": dtype, "views": out, "episode_lengths": [int(n) for n in lengths]}
