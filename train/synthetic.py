"""Synthetic in-memory runs: a trainer's parts without a dataset or a feature cache.

For cost and health checks where the data stack (lerobot, zarr) is not
installed, e.g. a bare GPU machine running ``benchmarks/gpu_check.py``:
seeded random episodes (frames, state, actions, one instruction), a feature
cache held in memory behind the interface the trainer reads (frame and clip ids
per episode, ``reader().read``, the teacher's record in ``provenance``) and,
for online mode, a clip source over the same frames. The run is put together
by :func:`wam4d.train.build.assemble_run`, so windows, statistics, model,
aligner and objective are those of a real run and ``Trainer.step`` is the one
step of every mode. Not exercised: decoding videos and reading cache shards
from disk (a cached step here reads memory, so the cached-vs-baseline figure
excludes the cache's I/O, which ``wam4d bench cost`` on a real cache includes).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np

from wam4d.config import TrainConfig
from wam4d.errors import Wam4dError
from wam4d.extract import TEACHERS
from wam4d.extract.teacher import Clip, Teacher, clip_policy, split_clips
from wam4d.models.blocks import block_names
from wam4d.models.inputs import Stats, model_hw, resize_frames
from wam4d.models.text import embed_text
from wam4d.store.episodes import DatasetInfo
from wam4d.store.identity import canonical
from wam4d.train.build import (
    RunParts,
    TeacherView,
    assemble_run,
    build_alignment,
    build_model,
    check_section,
)
from wam4d.train.data import EpisodeArrays

CAMERA = "observation.images.synthetic"
INSTRUCTION = "synthetic task"


@dataclass(frozen=True)
class SyntheticData:
    """Sizes of the synthetic episodes and of their cached teacher features."""

    episodes: int = 8
    length: int = 40  # frames per episode
    clip_frames: int = 40  # the clip policy: consecutive clips of at most this many frames
    frame_hw: tuple[int, int] = (64, 64)  # frames as a dataset would decode them
    state_dim: int = 8
    action_dim: int = 4
    seed: int = 0
    # cached features: "teacher" = the teacher's own (online and cached targets then agree),
    # "random" = one seeded block of the teacher's shape shared by all episodes (cost only)
    cached: Literal["teacher", "random"] = "random"


def synthetic_episodes(data: SyntheticData, hw: tuple[int, int]) -> EpisodeArrays:
    """Seeded random frames (resized to the model's ``hw``), state, actions and instruction."""
    rng = np.random.default_rng(data.seed)
    out = EpisodeArrays({}, {}, {}, {})
    for ep in range(data.episodes):
        frames = rng.integers(0, 256, size=(data.length, *data.frame_hw, 3), dtype=np.uint8)
        out.frames[ep] = resize_frames(frames, hw)
        out.state[ep] = rng.standard_normal((data.length, data.state_dim)).astype(np.float32)
        out.action[ep] = rng.standard_normal((data.length, data.action_dim)).astype(np.float32)
        out.instruction[ep] = INSTRUCTION
    return out


class MemorySource:
    """The dataset reader's interface (:class:`wam4d.store.episodes.DatasetSource`) over
    in-memory frames, for online mode; there is no geometry sidecar."""

    has_geometry = False

    def __init__(self, frames: dict[int, np.ndarray]):
        self._frames = frames

    @property
    def root(self) -> str:
        return "synthetic episodes"

    @property
    def num_episodes(self) -> int:
        return max(self._frames, default=-1) + 1

    @property
    def episode_lengths(self) -> list[int]:
        return [len(self._frames.get(ep, ())) for ep in range(self.num_episodes)]

    def frames(self, episode: int, key: str, frame_ids: np.ndarray) -> np.ndarray:
        return self._frames[episode][np.asarray(frame_ids, dtype=np.int64)]

    def geometry(self, episode: int, key: str, frame_ids: np.ndarray) -> Any:
        raise Wam4dError("synthetic episodes have no simulator geometry; use a teacher that "
                         "needs none (trace_anything, random)")


class MemoryCache:
    """Teacher features of synthetic episodes in memory, stored as float16 like a cache.

    Its own reader: ``read`` returns float32 ``[len(frame_ids), N, D]``."""

    dtype = "float16"

    def __init__(self, teacher: Teacher, view: str, grid: tuple[int, int],
                 features: dict[int, np.ndarray], clips: dict[int, list[np.ndarray]],
                 clip_frames: int = 40):
        self.view = view
        self._grid = grid
        self._dims = teacher.feature_dims()
        self.feature = next(iter(self._dims))
        self._features = features
        self._ids = {ep: np.concatenate(c) for ep, c in clips.items()}
        self._clips = {ep: np.concatenate([np.full(len(ids), i, np.int32) for i, ids in enumerate(c)])
                       for ep, c in clips.items()}
        self.provenance = {"teacher": teacher.fingerprint(), "synthetic": True,
                           "preprocessing": {"clip_policy": clip_policy(clip_frames, 1)}}
        doc = json.dumps(canonical(self.provenance), sort_keys=True)
        self.fingerprint = "synthetic-" + hashlib.sha256(doc.encode()).hexdigest()[:12]

    @classmethod
    def build(cls, teacher: Teacher, arrays: EpisodeArrays, data: SyntheticData,
              view: str = CAMERA) -> MemoryCache:
        """Cut every episode into clips and fill in their features (see ``SyntheticData.cached``)."""
        h, w = next(iter(arrays.frames.values())).shape[1:3]
        grid = teacher.grid(h, w)
        dim = next(iter(teacher.feature_dims().values()))
        name = next(iter(teacher.feature_dims()))
        clips = {ep: split_clips(len(frames), data.clip_frames) for ep, frames in arrays.frames.items()}
        block = None
        if data.cached == "random":
            rng = np.random.default_rng(data.seed + 1)
            block = rng.standard_normal((data.length, grid[0] * grid[1], dim)).astype(np.float16)
        features = {}
        for ep, frames in arrays.frames.items():
            if block is not None:
                features[ep] = block[: len(frames)]
                continue
            parts = [teacher.encode(Clip(ep, view, ids, frames[ids]))[name] for ids in clips[ep]]
            features[ep] = np.concatenate(parts).astype(np.float16)
        return cls(teacher, view, grid, features, clips, data.clip_frames)

    # what training reads of a feature cache
    @property
    def views(self) -> list[str]:
        return [self.view]

    def features(self, view: str) -> dict[str, int]:
        self._check_view(view)
        return dict(self._dims)

    def grid(self, view: str) -> tuple[int, int]:
        self._check_view(view)
        return self._grid

    def done_episodes(self) -> list[int]:
        return sorted(self._features)

    def frame_ids(self, ep: int) -> np.ndarray:
        return self._ids[ep].copy()

    def clip_ids(self, ep: int) -> np.ndarray:
        return self._clips[ep].copy()

    def reader(self) -> MemoryCache:
        return self

    def read(self, view: str, feature: str, ep: int, frame_ids: np.ndarray | list[int]) -> np.ndarray:
        self._check_view(view)
        if feature not in self._dims:
            raise KeyError(f"synthetic cache: no feature {feature!r} (it has {', '.join(self._dims)})")
        ids = np.asarray(frame_ids, dtype=np.int64)
        rows = np.searchsorted(self._ids[ep], ids)
        if (rows >= len(self._ids[ep])).any() or (self._ids[ep][np.minimum(rows, len(self._ids[ep]) - 1)]
                                                  != ids).any():
            raise Wam4dError(f"synthetic cache: episode {ep} has no features for frames {ids.tolist()}")
        return self._features[ep][rows].astype(np.float32)

    def _check_view(self, view: str) -> None:
        if view != self.view:
            raise Wam4dError(f"synthetic cache: no view {view!r} (it has {self.view!r})")


def synthetic_run(cfg: TrainConfig, data: SyntheticData, teacher: str = "trace_anything",
                  teacher_args: dict[str, Any] | None = None) -> RunParts:
    """The parts of a run of ``cfg`` on synthetic episodes; every episode trains (no validation).

    ``teacher``/``teacher_args`` build the cache's teacher (recorded as a real
    cache records it, so online mode rebuilds it through ``TEACHERS`` and checks
    its fingerprint); ``cfg.dataset`` and ``cfg.cache`` are not read."""
    check_section(cfg)
    info = DatasetInfo(root="synthetic", repo_id="synthetic", fps=10.0, camera=CAMERA,
                       cameras=[CAMERA], frame_hw=tuple(data.frame_hw),
                       state_key=cfg.state_key, action_key=cfg.action_key,
                       state_dim=data.state_dim, action_dim=data.action_dim,
                       episode_lengths=[data.length] * data.episodes, tasks=[INSTRUCTION],
                       collect={"synthetic": asdict(data)})
    hw = model_hw(info.frame_hw, cfg.image_size, cfg.patch)
    arrays = synthetic_episodes(data, hw)
    cache = None
    if cfg.mode != "baseline":
        cache = MemoryCache.build(TEACHERS.get(teacher).from_args(teacher_args or {}), arrays, data)
    model = build_model(cfg, info, hw)
    teacher = (TeacherView(info.camera, cache.features(info.camera), cache.grid(info.camera),
                           cache.provenance.get("teacher")) if cache is not None else None)
    alignment = build_alignment(cfg, model, teacher)
    episodes = list(range(data.episodes))
    stats = Stats.compute(arrays, episodes, action_norm=cfg.action_norm)
    text = {t: embed_text(t, model.cfg.text_dim) for t in sorted(set(arrays.instruction.values()))}
    parts = assemble_run(cfg, info, hw, model, alignment, block_names(model), cache, episodes, [],
                         arrays, stats, text)
    parts.source = MemorySource(arrays.frames)
    return parts
