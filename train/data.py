"""Training windows: LeRobotDataset frames, state, action chunk and instruction, plus
the cache window of the same frame ids; the dataset is read through the store's one reader,
:class:`~wam4d.store.episodes.DatasetSource`.

A window starting at dataset frame ``t`` of an episode holds the video frames
``t, t+s, ..., t+F*s`` (``s = train.frame_stride``, ``F = train.future_frames``;
frame ``t`` is the clean conditioning frame), the state at ``t`` and the actions
``t .. t+chunk-1``. With a cache, every frame id must be cached and all must
belong to the same teacher clip (features are clip-relative; windows never
cross clips). Frames are decoded once per episode with lerobot's own decoder
and kept in memory at the model resolution (uint8), so loader workers only
index arrays and read the memory-mapped cache.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from wam4d.errors import Wam4dError
from wam4d.models.inputs import Stats, normalise_frames, resize_frames
from wam4d.progress import bar
from wam4d.store.episodes import DatasetInfo, DatasetSource

# ----------------------------------------------------------------- dataset


@dataclass
class EpisodeArrays:
    """In-memory data of the episodes used for training (frames at model size)."""

    frames: dict[int, np.ndarray]  # ep -> uint8 [L, h, w, 3]
    state: dict[int, np.ndarray]  # ep -> float32 [L, S]
    action: dict[int, np.ndarray]  # ep -> float32 [L, A]
    instruction: dict[int, str]  # ep -> lerobot task string


def load_episodes(info: DatasetInfo, episodes: list[int], hw: tuple[int, int],
                  backend: str = "pyav", source: DatasetSource | None = None) -> EpisodeArrays:
    """Decode and resize the frames of ``episodes``; read their state, action and task.

    Everything comes from the store's :class:`DatasetSource` (``source``, else one opened
    with ``backend``), frames through the decoder that produced the cache, so model inputs
    and teacher inputs are the same pixels.
    """
    progress = bar(episodes, desc="decode episodes", unit="ep")
    source = source if source is not None else DatasetSource(info.root, backend)
    steps = source.steps(episodes, (info.state_key, info.action_key))
    out = EpisodeArrays({}, {}, {}, {})
    for ep in progress:
        n = len(steps[ep])
        if n != info.episode_lengths[ep]:
            raise Wam4dError(f"train.dataset: episode {ep} of {info.root} has {n} rows, "
                             f"its metadata says {info.episode_lengths[ep]}")
        frames = source.frames(ep, info.camera, np.arange(n))
        if len(frames) != n:
            raise Wam4dError(f"train.dataset: episode {ep} camera {info.camera} decoded "
                             f"{len(frames)} frames for {n} rows")
        out.frames[ep] = resize_frames(frames, hw)
        state = steps[ep].values[info.state_key].reshape(n, -1)
        out.state[ep] = state[:, list(info.state_index)] if info.state_index else state
        out.action[ep] = steps[ep].values[info.action_key].reshape(n, -1)
        out.instruction[ep] = steps[ep].task
    return out


# ----------------------------------------------------------------- windows


@dataclass(frozen=True)
class WindowSpec:
    future_frames: int
    frame_stride: int
    action_chunk: int

    @property
    def offsets(self) -> np.ndarray:
        return np.arange(self.future_frames + 1, dtype=np.int64) * self.frame_stride

    @property
    def span(self) -> int:
        return max(self.future_frames * self.frame_stride, self.action_chunk - 1)


def window_starts(length: int, spec: WindowSpec, cached_ids: np.ndarray | None = None,
                  clip_ids: np.ndarray | None = None) -> np.ndarray:
    """Valid start frames of an episode of ``length`` frames (see the module docstring)."""
    starts = np.arange(0, max(0, length - spec.span), dtype=np.int64)
    if cached_ids is None:
        return starts
    clip_of = {int(f): int(c) for f, c in zip(cached_ids, clip_ids, strict=True)}
    keep = []
    for t in starts:
        clips = {clip_of.get(int(t + o), -1) for o in spec.offsets}
        if len(clips) == 1 and -1 not in clips:
            keep.append(t)
    return np.asarray(keep, dtype=np.int64)


# ----------------------------------------------------------------- statistics
# of the loaded episodes and their training windows, computed once by the run (train/build.py)


def pixel_mean(arrays: EpisodeArrays, episodes: list[int], hw: tuple[int, int]) -> np.ndarray:
    """The per-pixel mean of ``episodes``' frames (uint8 at the model size ``hw``)."""
    total = np.zeros((*hw, 3), np.float64)
    count = 0
    for ep in episodes:
        frames = arrays.frames[ep]
        total += frames.sum(axis=0, dtype=np.float64)
        count += len(frames)
    return np.round(total / max(count, 1)).astype(np.uint8)


def target_rms(arrays: EpisodeArrays, windows: list[tuple[int, int]], spec: WindowSpec,
               video_target: str, max_windows: int = 1024) -> float:
    """RMS of the video target (normalised pixels) over evenly spaced training windows: the
    change from the current frame (``residual``) or the future frames (``frame``).

    The flow mixes the target with unit-variance noise; a residual of RMS ~0.1 would
    otherwise be buried in it (signal-to-noise 1 : 76 at t = 0.5) and its loss would be
    ~30x smaller than the action loss that shares the trunk."""
    total, count = 0.0, 0
    for ep, t in evenly(windows, max_windows):
        frames = arrays.frames[ep]
        now = frames[t].astype(np.float64) / 127.5 - 1.0
        for k in range(1, spec.future_frames + 1):
            future = frames[t + k * spec.frame_stride].astype(np.float64) / 127.5 - 1.0
            x = future - now if video_target == "residual" else future
            total += float(np.square(x).sum())
            count += x.size
    rms = (total / count) ** 0.5 if count else 1.0
    return rms if rms > 1e-6 else 1.0


def latent_target_rms(model: nn.Module, arrays: EpisodeArrays, windows: list[tuple[int, int]],
                      spec: WindowSpec, max_windows: int = 64, batch: int = 8) -> float:
    """RMS of the video target in the space of a learnt latent encoder (the VAE of ``wan``),
    over evenly spaced training windows: the pixel RMS says nothing about its latents."""
    picked = evenly(windows, max_windows)
    total, count = 0.0, 0
    with torch.no_grad():
        for i in range(0, len(picked), batch):
            frames = np.stack([arrays.frames[ep][t + spec.offsets] for ep, t in picked[i: i + batch]])
            z = model.encode_frames(normalise_frames(torch.from_numpy(frames)))
            x = model.future_target(z[:, 0], z[:, 1:]) * model.cfg.target_scale
            total += float(x.double().square().sum())
            count += x.numel()
    rms = (total / count) ** 0.5 if count else 1.0
    return rms if rms > 1e-6 else 1.0


class WindowDataset(torch.utils.data.Dataset):
    """Map-style dataset of windows ``(episode, start)``; optional cached teacher tokens and
    window latents."""

    def __init__(self, arrays: EpisodeArrays, windows: list[tuple[int, int]], spec: WindowSpec,
                 stats: Stats, text: dict[str, np.ndarray], cache_reader: Any = None, view: str = "",
                 feature: str = "", latents: Any = None):
        self.arrays = arrays
        self.windows = windows
        self.spec = spec
        self.stats = stats
        self.reader = cache_reader
        self.view, self.feature = view, feature
        self.latents = latents  # precomputed window latents (``window(ep, t)``), store.latents
        self.text = text  # instruction -> its embedding (every instruction of ``arrays``)
        self.clip_of: dict[int, dict[int, int]] = {}

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> dict[str, Any]:
        ep, t = self.windows[i]
        a, spec = self.arrays, self.spec
        ids = t + spec.offsets
        item = {
            "frames": torch.from_numpy(a.frames[ep][ids]),
            "state": torch.from_numpy(self.stats.norm_state(a.state[ep][t])),
            "actions": torch.from_numpy(self.stats.norm_action(a.action[ep][t: t + spec.action_chunk])),
            "text": torch.from_numpy(self.text[a.instruction[ep]]),
            "episode": torch.tensor(ep, dtype=torch.int64),
            "frame_ids": torch.from_numpy(ids),
        }
        if self.reader is not None:
            item["teacher"] = torch.from_numpy(self.reader.read(self.view, self.feature, ep, ids))
        if self.latents is not None:
            item["latents"] = torch.from_numpy(self.latents.window(ep, t))
        return item


def build_windows(episodes: list[int], lengths: dict[int, int], spec: WindowSpec,
                  cache: Any = None) -> list[tuple[int, int]]:
    """All valid windows of ``episodes`` (restricted to cached single-clip windows with a cache)."""
    out = []
    for ep in episodes:
        ids = clips = None
        if cache is not None:
            ids, clips = cache.frame_ids(ep), cache.clip_ids(ep)
        out += [(ep, int(t)) for t in window_starts(lengths[ep], spec, ids, clips)]
    return out


def evenly(items: list[Any], n: int) -> list[Any]:
    """At most ``n`` items spread evenly over ``items`` (deterministic)."""
    if len(items) <= n:
        return list(items)
    idx = np.linspace(0, len(items) - 1, n).round().astype(int)
    return [items[i] for i in idx]


class WindowSampler(torch.utils.data.Sampler[list[int]]):
    """Endless, seeded batch sampler that can start mid-epoch (for exact resume).

    Epoch ``e`` is a permutation drawn from ``(seed, e)``; global batches of
    ``batch_size * world`` are cut from it (the tail is dropped) and rank ``r``
    takes its slice. ``start`` counts the micro-batches already consumed.
    """

    def __init__(self, n: int, batch_size: int, seed: int, rank: int = 0, world: int = 1,
                 start: int = 0):
        if n < batch_size * world:
            raise Wam4dError(f"train.batch_size: {n} training windows cannot fill one batch of "
                             f"{batch_size} x {world} process(es); lower train.batch_size or add "
                             "episodes")
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.rank, self.world, self.start = rank, world, start
        self.per_epoch = n // (batch_size * world)

    def __iter__(self) -> Iterator[list[int]]:
        k = self.start
        while True:
            epoch, offset = divmod(k, self.per_epoch)
            order = np.random.default_rng([self.seed, epoch]).permutation(self.n)
            g = self.batch_size * self.world
            lo = offset * g + self.rank * self.batch_size
            yield order[lo: lo + self.batch_size].tolist()
            k += 1

    def __len__(self) -> int:  # one epoch (the iterator itself is endless)
        return self.per_epoch


def collate(items: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def worker_init(_worker_id: int) -> None:
    torch.set_num_threads(1)
