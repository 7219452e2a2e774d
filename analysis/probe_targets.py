"""Probe targets: where a source token's points land, or the teacher's feature correspondence.

For the trajectory-field teachers (``oracle``, ``geometric``) the target of
source token i is the distribution of where its points are at the destination
frame (``landing`` form): the teacher's field of the window's clip is rebuilt
(the same code and fingerprint as the cache's; the cache itself holds only
token means, not per-point positions), the splines of the query points of the
source frame that lie in WAM cell i are evaluated at the destination frame's
clip time, moved into that frame's camera and projected with the recorded
intrinsics; the target is the fraction of those points inside each cell j of
the WAM grid over the full image. Rules:

* Only the source frame's valid query points count (no depth, no surface: no
  trajectory). A point's cell is the WAM cell holding its pixel, cells tiling
  the dataset image uniformly (the WAM resizes whole frames).
* *Outside*: a point projecting outside the image or behind the camera at the
  destination frame is dropped and the rest renormalised; a source token with
  no point left has no target and is left out of the probe (both counted in
  ``outside`` of the summary). Occlusion is not: a hidden point counts where
  it is.
* *Moving* source: at least ``eval.probe_moving_share`` (default 0.1) of its
  landed points land outside its own cell. At the default WAM grid (8 x 8
  cells of 16 px at 128 px) the arm rarely carries half a token's points a
  whole cell within a window (16 frames): on the metaworld_cpu_v2 study's oracle
  cache no source had half of its points move a whole cell (the earlier rule),
  0.1 % (consecutive frames) and 1.2 % (first to last) have half of their mass
  leave their cell, and 6.8 % and 9.7 % a tenth (``benchmarks/bench_probe_motion.py``).

For every other teacher (``trace_anything``, ...) the target is the paper's
``softmax_j(cos(z_src,i, z_dst,j) / tau)`` on the cached tokens pooled to the
WAM grid (``cosine`` form), and a source is moving when the arg-max is not its
own position.

``f2f`` pairs consecutive frames of the window, ``dest`` the first with the last.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wam4d.errors import Wam4dError
from wam4d.extract.clips import read_clip

PROBE_KINDS = ("f2f", "dest")
FIELD_TEACHERS = ("oracle", "geometric")
FORMS = ("auto", "landing", "cosine")
MOVING_SHARE = 0.1  # eval.probe_moving_share's default


def frame_pairs(frames: int, kind: str) -> list[tuple[int, int]]:
    """(source, destination) window frames of probe ``kind``."""
    if kind not in PROBE_KINDS:
        raise ValueError(f"probe kind {kind!r}; choose {', '.join(PROBE_KINDS)}")
    if frames < 2:
        raise ValueError(f"probe windows need at least 2 frames, got {frames}")
    return [(k, k + 1) for k in range(frames - 1)] if kind == "f2f" else [(0, frames - 1)]


@dataclass
class Targets:
    """Targets of one probe kind: per window and frame pair, a distribution per source token."""

    dist: np.ndarray  # [W, P, N, N]
    keep: np.ndarray  # [W, P, N] bool: the source has a target
    moving: np.ndarray  # [W, P, N] bool
    counts: dict[str, int] = field(default_factory=dict)  # points: valid, outside; sources: dropped

    def select(self, windows: np.ndarray) -> Targets:
        """The targets of some windows (a boolean mask or indices)."""
        return Targets(self.dist[windows], self.keep[windows], self.moving[windows], self.counts)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / (np.linalg.norm(x, axis=-1, keepdims=True) + 1e-12)


def correspondence(z_src: np.ndarray, z_dst: np.ndarray, tau: float) -> np.ndarray:
    """Teacher target distributions [..., N_src, N_dst] from features [..., N, D]."""
    s = _unit(np.asarray(z_src, np.float64)) @ np.swapaxes(_unit(np.asarray(z_dst, np.float64)), -1, -2)
    s = s / tau
    s -= s.max(axis=-1, keepdims=True)
    e = np.exp(s)
    return e / e.sum(axis=-1, keepdims=True)


def cosine_targets(z: np.ndarray, kind: str, tau: float) -> Targets:
    """The paper's targets from pooled teacher tokens ``z`` [W, F, N, D]."""
    pairs = frame_pairs(z.shape[1], kind)
    dist = np.stack([correspondence(z[:, s], z[:, d], tau) for s, d in pairs], axis=1)
    n = z.shape[2]
    moving = dist.argmax(-1) != np.arange(n)
    return Targets(dist, np.ones(dist.shape[:3], bool), moving, {"sources_dropped": 0})


def cell_of(uv: np.ndarray, image_hw: tuple[int, int], grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Row-major WAM cell of pixel positions ``uv`` [..., 2] (pixel centres at integers) and whether
    they are inside the image."""
    h, w = image_hw
    rows, cols = grid
    x = np.floor((uv[..., 0] + 0.5) * cols / w).astype(np.int64)
    y = np.floor((uv[..., 1] + 0.5) * rows / h).astype(np.int64)
    inside = (x >= 0) & (x < cols) & (y >= 0) & (y < rows)
    return np.clip(y, 0, rows - 1) * cols + np.clip(x, 0, cols - 1), inside


def landing(query_uv: np.ndarray, dest_uv: np.ndarray, ok: np.ndarray, image_hw: tuple[int, int],
            grid: tuple[int, int], moving_share: float = MOVING_SHARE,
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Landing distributions of one frame pair (rules in the module docstring).

    ``query_uv`` [Q, 2] source pixels, ``dest_uv`` [Q, 2] their positions at the
    destination, ``ok`` [Q] valid and in front of the camera. Returns dist
    [N, N], keep [N], moving [N] and the number of valid points that left.
    """
    n = grid[0] * grid[1]
    src, _ = cell_of(np.asarray(query_uv, np.float64), image_hw, grid)
    dst, inside = cell_of(np.asarray(dest_uv, np.float64), image_hw, grid)
    land = ok & inside
    counts = np.zeros((n, n))
    np.add.at(counts, (src[land], dst[land]), 1.0)
    total = counts.sum(1)
    keep = total > 0
    dist = counts / np.maximum(total, 1.0)[:, None]
    moving = keep & (1.0 - np.diagonal(dist) >= moving_share - 1e-12)
    return dist, keep, moving, int((ok & ~inside).sum())


def field_targets(windows: Iterable[tuple[Any, np.ndarray]], grid: tuple[int, int],
                  kinds: tuple[str, ...] = PROBE_KINDS,
                  moving_share: float = MOVING_SHARE) -> dict[str, Targets]:
    """Landing targets of windows given one at a time as (trajectory field of the window's clip,
    clip rows of the window's frames [F]); a field is dropped as soon as its window is done."""
    parts: dict[str, list[list[np.ndarray]]] = {k: [[], [], []] for k in kinds}
    counts = {k: {"points_valid": 0, "points_outside": 0} for k in kinds}
    for fld, rows in windows:
        for kind in kinds:
            per_pair = []
            for s, d in frame_pairs(len(rows), kind):
                uv, front = fld.image_positions(int(rows[s]), int(rows[d]))
                ok = np.asarray(fld.valid[rows[s]], bool)
                dist, keep, moving, left = landing(fld.query_uv, uv, ok & front, fld.image_size, grid,
                                                  moving_share)
                counts[kind]["points_valid"] += int(ok.sum())
                counts[kind]["points_outside"] += left + int((ok & ~front).sum())
                per_pair.append((dist, keep, moving))
            for i in range(3):
                parts[kind][i].append(np.stack([p[i] for p in per_pair]))
    if not parts[kinds[0]][0]:
        raise ValueError("no windows given for probe targets")
    out = {}
    for kind in kinds:
        dist, keep, moving = (np.stack(a) for a in parts[kind])
        out[kind] = Targets(dist, keep, moving, {**counts[kind], "sources_dropped": int((~keep).sum())})
    return out


class ClipFields:
    """Trajectory fields of the clips of cached windows, rebuilt with the cache's own teacher."""

    def __init__(self, cache: Any, view: str, dataset_root: str):
        from wam4d.store.episodes import DatasetSource
        from wam4d.train.online import rebuild_teacher

        prov = cache.provenance or {}
        backend = ((prov.get("preprocessing") or {}).get("decoder") or {}).get("video_backend", "pyav")
        self.source = DatasetSource(dataset_root, backend)
        try:
            self.teacher = rebuild_teacher(prov.get("teacher"), self.source.has_geometry,
                                           where=f"cache {cache.path}")
        except Wam4dError as err:
            raise Wam4dError(f"eval.probe_target: landing targets rebuild the cache's teacher, which "
                             f"failed ({err}); fix that, or set eval.probe_target=cosine") from None
        if self.teacher.needs_geometry and not self.source.has_geometry:
            raise Wam4dError(f"{self.source.sidecar_path}: no geometry sidecar, which the landing "
                             f"targets of the {self.teacher.name} teacher need; set eval.dataset to "
                             "the dataset the cache was made from, or eval.probe_target=cosine")
        self.cache, self.view = cache, view
        self.policy = (prov.get("preprocessing") or {}).get("clip_policy")  # the clips' times
        self._last: tuple[tuple[int, int], Any] | None = None

    def window(self, ep: int, frame_ids: np.ndarray) -> tuple[Any, np.ndarray]:
        """(field of the clip holding the window, clip rows of its frames)."""
        ids, clips = self.cache.frame_ids(ep), self.cache.clip_ids(ep)
        rows = np.searchsorted(ids, frame_ids)
        if np.any(rows >= len(ids)) or np.any(ids[np.minimum(rows, len(ids) - 1)] != frame_ids):
            raise Wam4dError(f"episode {ep}: frames {frame_ids.tolist()} are not all cached")
        clip = np.unique(clips[rows])
        if len(clip) != 1:
            raise Wam4dError(f"episode {ep}: window {frame_ids.tolist()} crosses teacher clips")
        clip_ids = ids[clips == clip[0]]
        key = (int(ep), int(clip[0]))
        if self._last is None or self._last[0] != key:  # windows come sorted: one clip at a time
            c = read_clip(self.source, ep, self.view, clip_ids, geometry=self.teacher.needs_geometry,
                          policy=self.policy)
            self._last = (key, self.teacher.field(c))
        return self._last[1], np.searchsorted(clip_ids, frame_ids)


def choose_form(requested: str, teacher: str | None) -> str:
    """``landing`` or ``cosine`` for ``eval.probe_target`` and the cache's teacher."""
    if requested not in FORMS:
        raise Wam4dError(f"eval.probe_target: {requested!r}; choose {', '.join(FORMS)}")
    if requested == "auto":
        return "landing" if teacher in FIELD_TEACHERS else "cosine"
    if requested == "landing" and teacher not in FIELD_TEACHERS:
        raise Wam4dError(f"eval.probe_target=landing needs a trajectory-field teacher "
                         f"({', '.join(FIELD_TEACHERS)}); the probe cache's teacher is {teacher!r}: "
                         "set eval.cache to such a cache or eval.probe_target=cosine")
    return requested


def window_targets(tokens: Any, form: str, tau: float, grid: tuple[int, int],
                   moving_share: float = MOVING_SHARE) -> dict[str, Targets]:
    """Targets of both probe kinds for the windows of :class:`~wam4d.analysis.windows.WindowTokens`."""
    if form == "cosine":
        return {kind: cosine_targets(tokens.z, kind, tau) for kind in PROBE_KINDS}
    from wam4d.progress import bar
    from wam4d.store.cache import FeatureCache

    src = tokens.source
    fields = ClipFields(FeatureCache.open(src["cache"]), src["view"], src["dataset"])
    items = zip(tokens.windows, tokens.frame_ids, strict=True)
    return field_targets((fields.window(ep, ids) for (ep, _), ids in
                          bar(items, total=len(tokens.windows), desc="probe targets", unit="win")), grid,
                         moving_share=moving_share)
