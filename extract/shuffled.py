"""The ``shuffled`` teacher: a true null target made of another cache's own features.

It reads an existing feature cache (``teacher_args.source``, built by any
teacher from the same dataset with the same clip policy) and reassigns its
values so that they no longer correspond to the demonstration, while every
value stays what the source teacher produced:

* ``mode: episode`` -- episode ``e`` takes the features of episode ``pi(e)``,
  where ``pi`` is a seeded derangement of all episodes (no episode keeps its
  own), at the same relative time and for the same camera: cached frame ``r``
  of an episode with ``n`` cached frames takes cached frame
  ``floor(r * (n' - 1) / (n - 1) + 1/2)`` of the partner's ``n'`` (round half
  up; a one-frame episode takes frame 0). The target then still has the
  statistics of a real demonstration (static tokens, moving objects, their
  timing), just of another one.
* ``mode: tokens`` -- within each episode the token positions are permuted by
  one seeded derangement ``sigma_e`` of the N tokens, the same for every frame:
  token ``i`` carries the source's features of token ``sigma_e(i)``. One
  permutation per episode (not per frame) keeps each token's temporal
  statistics -- a static source token stays exactly constant, so the exact
  zeros of its frame differences and the destination structure survive -- and
  only breaks the correspondence between a token and the image region it
  covers. A fresh permutation per frame would instead make every token change
  every frame, a target with far more motion than any real one.

In both modes the multiset of values of every output frame equals that of one
source frame (its per-frame marginals are the source's), and the output cache
has the source's grid, feature names, dims and clip layout, so training reads
it like any cache. The fingerprint records the source cache's fingerprint and
teacher next to the mode and seed.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal

import numpy as np

from wam4d.configtools import field
from wam4d.errors import Wam4dError
from wam4d.extract.teacher import Clip, Teacher

_KEEP_EPISODES = 4  # source episodes held in memory at once (one per view and partner)


@dataclass(frozen=True)
class ShuffledConfig:
    source: str = field("", doc="path of the feature cache whose features are reassigned")
    mode: Literal["episode", "tokens"] = field(
        "episode", doc="episode: another episode's features at the same relative time; "
        "tokens: token positions permuted within each episode (one permutation for all frames)")
    seed: int = field(0, min=0, doc="seed of the derangement")


def derangement(n: int, rng: np.random.Generator) -> np.ndarray:
    """A uniformly drawn permutation of ``n`` items without fixed points (rejection sampling)."""
    if n < 2:
        raise ValueError(f"a derangement needs at least 2 items, got {n}")
    while True:  # about e = 2.7 draws on average
        perm = rng.permutation(n)
        if not np.any(perm == np.arange(n)):
            return perm


def relative_rows(n: int, n_partner: int) -> np.ndarray:
    """Row of the partner (``n_partner`` cached frames) for each of ``n`` rows at equal relative time."""
    if n <= 1:
        return np.zeros(max(n, 0), dtype=np.int64)
    return np.floor(np.arange(n) * (n_partner - 1) / (n - 1) + 0.5).astype(np.int64)


class ShuffledTeacher(Teacher):
    """Null target: an existing cache's features, reassigned across episodes or token positions."""

    name = "shuffled"
    Config = ShuffledConfig

    @classmethod
    def from_args(cls, args: dict[str, Any] | None) -> Teacher:
        if args and "source_teacher" in args:
            raise Wam4dError("teacher shuffled: teacher_args.source_teacher names a sibling arm's cache and "
                             "is resolved by `wam4d compare`; with `wam4d extract` give teacher_args.source, "
                             "the path of an existing feature cache")
        teacher = super().from_args(args)
        if not teacher.config.source:
            raise Wam4dError("teacher shuffled: set extract.teacher_args.source to the feature cache whose "
                             "features it reassigns (e.g. a cache made with --extract.teacher=oracle)")
        return teacher

    # -- the source -----------------------------------------------------------
    @cached_property
    def source(self) -> Any:
        from wam4d.store.cache import FeatureCache

        path = self.config.source
        try:
            cache = FeatureCache.open(path)
        except Wam4dError as err:
            raise Wam4dError(f"teacher shuffled: source {err}") from None
        missing = cache.missing_episodes()
        if missing:
            raise Wam4dError(f"teacher shuffled: source cache {path} lacks {len(missing)} episode(s) "
                             f"({missing[:8]}); finish it with `wam4d extract --resume` first")
        if self.config.mode == "episode" and cache.num_episodes < 2:
            raise Wam4dError(f"teacher shuffled: mode episode needs at least 2 episodes, source {path} "
                             f"holds {cache.num_episodes}")
        dims = {v: cache.features(v) for v in cache.views}
        if len({tuple(sorted(d.items())) for d in dims.values()}) != 1:
            raise Wam4dError(f"teacher shuffled: source {path} has different features per view ({dims}); "
                             "extract one camera at a time (extract.cameras)")
        return cache

    @cached_property
    def _partners(self) -> np.ndarray:
        return derangement(self.source.num_episodes, np.random.default_rng([self.config.seed, 0]))

    def partner(self, episode: int) -> int:
        """The episode whose features episode ``episode`` takes (itself in mode ``tokens``)."""
        if self.config.mode == "tokens":
            return int(episode)
        return int(self._partners[self._episode(episode)])

    def token_permutation(self, episode: int, tokens: int) -> np.ndarray:
        """``sigma``: token ``i`` takes the source's token ``sigma[i]`` (identity in mode ``episode``)."""
        if self.config.mode == "episode":
            return np.arange(tokens)
        return derangement(tokens, np.random.default_rng([self.config.seed, 1, self._episode(episode)]))

    def _episode(self, episode: int) -> int:
        if not 0 <= int(episode) < self.source.num_episodes:
            raise Wam4dError(f"teacher shuffled: episode {episode} is not in source cache "
                             f"{self.config.source} (episodes 0..{self.source.num_episodes - 1})")
        return int(episode)

    def fingerprint(self) -> dict[str, Any]:
        fp = super().fingerprint()
        src = self.source
        fp["source"] = {"fingerprint": src.fingerprint, "teacher": src.provenance.get("teacher"),
                        "clip_policy": (src.provenance.get("preprocessing") or {}).get("clip_policy")}
        return fp

    def check_plan(self, provenance: dict[str, Any]) -> None:
        """The job must cover the source's dataset, cameras and clip policy (else nothing lines up)."""
        src, path = self.source, self.config.source
        have = src.provenance
        lengths = (provenance.get("dataset") or {}).get("episode_lengths")
        if lengths != list(src.layout["episode_lengths"]):
            raise Wam4dError(f"teacher shuffled: the dataset's episodes ({len(lengths or [])}) differ from "
                             f"those of source cache {path} ({src.num_episodes}, other lengths); set "
                             "extract.dataset to the dataset the source was extracted from")
        policy = (provenance.get("preprocessing") or {}).get("clip_policy")
        source_policy = (have.get("preprocessing") or {}).get("clip_policy")
        if policy != source_policy:
            raise Wam4dError(f"teacher shuffled: clip policy {policy} differs from source cache {path}'s "
                             f"{source_policy}; set extract.clip_frames and extract.frame_stride to the "
                             "source's so that both caches hold the same frames and clips")
        cameras = (provenance.get("dataset") or {}).get("camera_keys") or []
        absent = [c for c in cameras if c not in src.views]
        if absent:
            raise Wam4dError(f"teacher shuffled: camera(s) {absent} are not in source cache {path} "
                             f"(views {src.views}); set extract.cameras to some of those")

    # -- the teacher interface ------------------------------------------------
    def grid(self, height: int, width: int) -> tuple[int, int]:
        sizes = (self.source.provenance.get("preprocessing") or {}).get("input_size") or {}
        grids = {self.source.grid(v) for v in self.source.views if list(sizes.get(v, [])) == [height, width]}
        if len(grids) != 1:
            raise Wam4dError(f"teacher shuffled: source cache {self.config.source} was not extracted from "
                             f"{height}x{width} frames (its views: {sizes}); use the source's dataset")
        return grids.pop()

    def feature_dims(self) -> dict[str, int]:
        return self.source.features(self.source.views[0])

    @cached_property
    def _held(self) -> OrderedDict[tuple[str, int], dict[str, np.ndarray]]:
        return OrderedDict()

    def _episode_features(self, view: str, episode: int) -> dict[str, np.ndarray]:
        """All cached frames of one source episode and view, ``{feature: [n, N, D]}`` (kept a while)."""
        key = (view, episode)
        if key not in self._held:
            ids = self.source.frame_ids(episode)
            self._held[key] = {f: self.source.read(view, f, episode, ids) for f in self.feature_dims()}
            while len(self._held) > _KEEP_EPISODES:
                self._held.popitem(last=False)
        self._held.move_to_end(key)
        return self._held[key]

    def encode(self, clip: Clip) -> dict[str, np.ndarray]:
        src, view, ep = self.source, clip.camera, self._episode(clip.episode)
        if view not in src.views:
            raise Wam4dError(f"teacher shuffled: view {view} is not in source cache {self.config.source}")
        ids = src.frame_ids(ep)
        want = np.asarray(clip.frame_ids, dtype=np.int64)
        rows = np.searchsorted(ids, want)
        ok = (rows < len(ids)) & (ids[np.minimum(rows, len(ids) - 1)] == want)
        if not ok.all():
            raise Wam4dError(f"teacher shuffled: episode {ep} frames {want[~ok][:6].tolist()} are not cached "
                             f"in source cache {self.config.source}; use the source's clip policy")
        other = self.partner(ep)
        feats = self._episode_features(view, other)
        n_other = len(next(iter(feats.values())))
        rows = relative_rows(len(ids), n_other)[rows]
        tokens = math.prod(src.grid(view))
        perm = self.token_permutation(ep, tokens)
        return {name: np.ascontiguousarray(values[rows][:, perm]) for name, values in feats.items()}
