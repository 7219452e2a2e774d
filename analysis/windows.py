"""Paired WAM / teacher tokens on dataset windows, for the probe and similarity analyses.

A window is what the trainer sees: dataset frames ``t, t+s, ..., t+F*s`` of
one episode, every one cached and all in the same teacher clip (the trainer's
own window rule, :func:`wam4d.train.data.build_windows`). For each window the
frozen policy encodes the current frame with the true future frames noised
to flow time ``t_flow`` (``Policy.block_features``) and returns the video
tokens of the requested blocks; the cached teacher tokens of the same frame
ids are pooled onto the WAM's token grid with the trainer's
:func:`~wam4d.train.align.pool_grid`. Frames, states and instructions come
from the trainer's own loader at the dataset resolution.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wam4d.errors import Wam4dError
from wam4d.progress import bar


@dataclass
class WindowTokens:
    """Tokens of W windows: ``h[block]`` [W, F, N, Dh], ``z`` [W, F, N, Dz], the dataset frame ids
    ``frame_ids`` [W, F]; ``others[name][block]`` are the tokens of further models (same windows)."""

    h: dict[int, np.ndarray]
    z: np.ndarray
    windows: list[tuple[int, int]]
    source: dict[str, Any]
    frame_ids: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.int64))
    others: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)

    def episodes(self) -> np.ndarray:
        return np.array([ep for ep, _ in self.windows])


def open_cache(ctx: Any) -> tuple[Any, str, str, str]:
    """The feature cache of the analyses, its path, view (camera key) and feature name."""
    from wam4d.store.cache import FeatureCache

    meta = getattr(ctx.policy, "meta", {}) or {}
    recorded = meta.get("cache") or {}
    path = ctx.cfg.cache or recorded.get("path", "")
    if not path:
        raise Wam4dError("this checkpoint was trained without a feature cache; set eval.cache to a "
                         "cache of its training dataset (made by `wam4d extract`)")
    if not Path(path).exists():
        raise Wam4dError(f"{path}: feature cache not found; set eval.cache (or re-run `wam4d extract`)")
    cache = FeatureCache.open(path)
    view = recorded.get("view") or ctx.policy.camera
    if view not in cache.views:
        raise Wam4dError(f"{path}: cache has no view {view!r} (views: {', '.join(cache.views)}); the "
                         f"checkpoint sees {ctx.policy.camera}")
    feats = cache.features(view)
    feature = getattr(ctx, "feature", "") or recorded.get("feature") or next(iter(feats))
    if feature not in feats:
        raise Wam4dError(f"{path}: view {view} has no feature {feature!r} ({', '.join(feats)})")
    return cache, str(path), view, feature


def open_training_dataset(ctx: Any) -> tuple[str, Any]:
    """The root of the policy's training dataset and what the trainer's loader reads of it."""
    from wam4d.store.episodes import inspect_dataset

    policy = ctx.policy
    root = ctx.cfg.dataset or ctx.info.dataset_root or policy.dataset_root
    if not root or not Path(root).exists():
        raise Wam4dError(f"training dataset {root!r} not found; set eval.dataset to its root")
    ds_meta = policy.meta.get("dataset", {})
    return root, inspect_dataset(root, policy.camera, ds_meta.get("state_key", "observation.state"),
                                 ds_meta.get("action_key", "action"))


def load_window_tokens(ctx: Any, blocks: list[int], *, max_windows: int, t_flow: float = 0.0,
                       seed: int = 0, others: dict[str, Any] | None = None) -> WindowTokens:
    """WAM tokens of ``blocks`` and pooled teacher tokens for up to ``max_windows`` windows
    (and the tokens of the policies ``others``, e.g. the untrained model, on the same inputs)."""
    import torch

    from wam4d.train.align import pool_grid
    from wam4d.train.data import WindowSpec, build_windows, evenly, load_episodes

    policy = ctx.policy
    cache, cache_path, view, feature = open_cache(ctx)
    root, info = open_training_dataset(ctx)
    if cache.num_episodes != len(info.episode_lengths):
        raise Wam4dError(f"cache {cache_path} holds {cache.num_episodes} episodes, dataset {root} "
                         f"{len(info.episode_lengths)}: set eval.cache / eval.dataset to a matching pair")
    spec = WindowSpec(policy.future_frames, policy.frame_stride, policy.action_chunk)
    lengths = dict(enumerate(info.episode_lengths))
    windows = evenly(build_windows(cache.done_episodes(), lengths, spec, cache), max_windows)
    if len(windows) < 2:
        raise Wam4dError(f"only {len(windows)} complete window(s) of {len(spec.offsets)} frames in the "
                         "cache; extract more episodes or lower train.frame_stride")
    arrays = load_episodes(info, sorted({ep for ep, _ in windows}), info.frame_hw)
    reader = cache.reader()
    grid_t, grid_h = cache.grid(view), tuple(policy.model.cfg.grid)
    models = {"": policy, **(others or {})}
    hs: dict[str, dict[int, list[np.ndarray]]] = {m: {b: [] for b in blocks} for m in models}
    zs = []
    for i, (ep, t) in enumerate(bar(windows, desc="window tokens", unit="win")):
        ids = t + spec.offsets
        frames = arrays.frames[ep]
        for name, model in models.items():
            feats = model.block_features(frames[t], arrays.state[ep][t], arrays.instruction[ep], blocks,
                                         future=frames[ids[1:]], t=t_flow, seed=seed + i)
            for b in blocks:
                hs[name][b].append(feats[b].float().numpy())
        z = torch.from_numpy(np.asarray(reader.read(view, feature, ep, ids), np.float32))
        zs.append(pool_grid(z, grid_t, grid_h).numpy())
    source = {"cache": str(Path(cache_path).resolve()),
              "cache_fingerprint": cache.fingerprint, "view": view, "feature": feature,
              "teacher": (cache.provenance or {}).get("teacher", {}).get("name"),
              "teacher_grid": list(grid_t), "wam_grid": list(grid_h), "dataset": str(root),
              "windows": len(windows), "frames_per_window": len(spec.offsets),
              "frame_stride": spec.frame_stride, "flow_time": t_flow}
    stacked = {m: {b: np.stack(v) for b, v in per.items()} for m, per in hs.items()}
    ids = np.stack([t + spec.offsets for _, t in windows])
    return WindowTokens(stacked.pop(""), np.stack(zs), windows, source, ids, stacked)
