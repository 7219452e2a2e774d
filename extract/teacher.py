"""The teacher interface: a frozen model that maps one clip of one camera to tokens.

A teacher sees a :class:`Clip` (frames of one camera view of one episode, with
their dataset frame ids and, for simulator data, the geometry sidecar slice)
and returns per-token features ``{name: [F, N, D]}`` on its own token grid
(``N = rows * cols``, tokens row-major). Features may depend on the whole clip
(Trace Anything attends across frames; trajectory fields are clip-relative),
so the clip policy (:func:`plan_clips`, :func:`clip_times`) is part of the
cache identity. A policy is named by ``extract.clip_policy`` and recorded in
cache provenance by :func:`clip_policy`; the same record gives back each
clip's frames and clip times, so online training rebuilds exactly the cached
clips:

* ``balanced_disjoint``: the frames ``0, s, 2s, ...`` cut into balanced,
  disjoint clips of at most ``clip_frames`` (:func:`split_clips`);
* ``official_subsample``: Trace Anything's own inference script: the whole
  episode ``0, s, 2s, ...`` is one clip; if it has more than 40 frames it is
  subsampled with stride ``n // 39``, and each kept frame keeps the time
  ``i / (n - 1)`` of its index ``i`` among the ``n`` frames before subsampling;
* ``whole_segment``: 4D-WAM's released extraction: every frame ``0, s, 2s,
  ...`` of the episode (the only segment a wam4d dataset has) jointly, no cap.

Clip time is ``i / (F - 1)`` over the clip's own ``F`` frames except under
``official_subsample``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from wam4d.configtools import build, to_dict
from wam4d.errors import Wam4dError
from wam4d.store.geometry import ClipGeometry

CLIP_POLICIES = ("balanced_disjoint", "official_subsample", "whole_segment")
# Trace Anything's inference script runs videos of up to 40 frames as they are.
OFFICIAL_MAX_FRAMES = 40


@dataclass
class Clip:
    """Frames of one camera view of one episode, as a teacher sees them."""

    episode: int
    camera: str
    frame_ids: np.ndarray  # [F] int64 dataset frame indices within the episode
    frames: np.ndarray  # [F, H, W, 3] uint8 RGB
    geometry: ClipGeometry | None = None
    times: np.ndarray | None = None  # [F] clip time in [0, 1] set by the clip policy

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    def frame_times(self) -> np.ndarray:
        """Clip time of each frame (float64): ``times`` when the policy set them, else
        ``i / (F - 1)`` (a single frame sits at 0)."""
        n = len(self)
        if self.times is None:
            return np.arange(n, dtype=np.float64) / max(n - 1, 1)
        t = np.asarray(self.times, dtype=np.float64)
        if t.shape != (n,) or not np.all((t >= 0) & (t <= 1)):
            raise Wam4dError(f"episode {self.episode}, camera {self.camera}: clip times "
                             f"{t.tolist()[:4]}... must be {n} values in [0, 1], one per frame")
        return t


class Teacher(ABC):
    """Base class of the teachers registered in ``wam4d.extract.TEACHERS``."""

    name: ClassVar[str]
    Config: ClassVar[type]  # a frozen dataclass of the teacher's options
    needs_geometry: ClassVar[bool] = False
    # A static token's features are exactly equal in every frame (trajectory
    # fields of fixed points); training then masks L_motion to moving tokens.
    exact_static: ClassVar[bool] = False

    def __init__(self, config: Any):
        self.config = config

    @classmethod
    def from_args(cls, args: dict[str, Any] | None) -> Teacher:
        """Build from ``extract.teacher_args``; unknown options fail naming the teacher."""
        return cls(build(cls.Config, args or {}, f"extract.teacher_args (teacher {cls.name})"))

    def fingerprint(self) -> dict[str, Any]:
        """The teacher's recorded identity: its name, its full arguments and what checks them.

        ``args`` holds every option (``extract.teacher_args`` with the defaults
        filled in, after :meth:`resolve`), so online training can build the same
        teacher again; subclasses add what checks those arguments (library
        versions, sizes, precision). A teacher that reads a weights file takes
        its path as the option ``weights`` and records the file's sha256 under
        ``fingerprint()["weights"]["sha256"]``: a moved file is accepted only
        if its hash is the recorded one.
        """
        return {"name": self.name, "args": to_dict(self.config)}

    def resolve(self, *, has_geometry: bool) -> Teacher:
        """This teacher adapted to a dataset (e.g. its depth source); the default is unchanged."""
        return self

    def check_plan(self, provenance: dict[str, Any]) -> None:
        """Refuse, before any work, a job this teacher cannot serve (given the job's provenance:
        dataset, cameras, clip policy); the default accepts every job."""
        return None

    @abstractmethod
    def grid(self, height: int, width: int) -> tuple[int, int]:
        """Token grid (rows, cols) for input frames of ``height`` x ``width``."""

    @abstractmethod
    def feature_dims(self) -> dict[str, int]:
        """Feature names and their per-token dims."""

    @abstractmethod
    def encode(self, clip: Clip) -> dict[str, np.ndarray]:
        """Features ``{name: [F, rows*cols, D] float32}`` of one clip."""


def split_clips(length: int, clip_frames: int, stride: int = 1) -> list[np.ndarray]:
    """The ``balanced_disjoint`` policy: frame ids ``0, s, 2s, ...`` cut into balanced, disjoint clips.

    ``ceil(n / clip_frames)`` consecutive clips whose sizes differ by at most
    one, so that no clip is a tiny remainder. Each id belongs to exactly one clip.
    """
    ids = np.arange(0, length, stride, dtype=np.int64)
    if len(ids) == 0:
        return []
    n_clips = math.ceil(len(ids) / clip_frames)
    return [part for part in np.array_split(ids, n_clips) if len(part)]


def check_policy(kind: Any, where: str = "extract.clip_policy") -> str:
    """``kind`` if it names a clip policy, else an error listing the ones there are."""
    if kind not in CLIP_POLICIES:
        raise Wam4dError(f"{where}: unknown clip policy {kind!r}; this wam4d knows "
                         f"{', '.join(CLIP_POLICIES)}")
    return str(kind)


def clip_policy(clip_frames: int, stride: int, kind: str = "balanced_disjoint") -> dict[str, Any]:
    """The clip policy as recorded in cache provenance (the parameters it uses, nothing else)."""
    check_policy(kind)
    if kind == "balanced_disjoint":
        return {"kind": kind, "clip_frames": int(clip_frames), "frame_stride": int(stride)}
    if kind == "official_subsample":
        return {"kind": kind, "frame_stride": int(stride), "max_frames": OFFICIAL_MAX_FRAMES}
    return {"kind": kind, "frame_stride": int(stride)}


def _video(length: int, policy: Mapping[str, Any]) -> np.ndarray:
    return np.arange(0, length, int(policy["frame_stride"]), dtype=np.int64)


def plan_clips(policy: Mapping[str, Any], length: int) -> list[np.ndarray]:
    """Frame ids of every clip of an episode of ``length`` frames under a recorded policy."""
    kind = check_policy(policy.get("kind"), "clip policy")
    if kind == "balanced_disjoint":
        return split_clips(length, int(policy["clip_frames"]), int(policy["frame_stride"]))
    ids = _video(length, policy)
    if len(ids) == 0:
        return []
    limit = int(policy["max_frames"]) if kind == "official_subsample" else 0
    if limit and len(ids) > limit:
        ids = ids[::len(ids) // (limit - 1)]
    return [ids]


def clip_times(policy: Mapping[str, Any], length: int, frame_ids: np.ndarray) -> np.ndarray:
    """Clip time of each frame of one clip (``frame_ids``) of an episode of ``length`` frames.

    ``official_subsample``: ``i / (n - 1)`` with ``i`` the frame's index among
    the ``n`` frames ``0, s, 2s, ...`` of the episode (before subsampling);
    every other policy: ``j / (F - 1)`` over the clip's own ``F`` frames.
    """
    ids = np.asarray(frame_ids, dtype=np.int64)
    kind = check_policy(policy.get("kind"), "clip policy")
    if kind != "official_subsample":
        return np.arange(len(ids), dtype=np.float64) / max(len(ids) - 1, 1)
    n = len(_video(length, policy))
    return (ids // int(policy["frame_stride"])).astype(np.float64) / max(n - 1, 1)
