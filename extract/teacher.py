"""The teacher interface: a frozen model that maps one clip of one camera to tokens.

A teacher sees a :class:`Clip` (frames of one camera view of one episode, with
their dataset frame ids and, for simulator data, the geometry sidecar slice)
and returns per-token features ``{name: [F, N, D]}`` on its own token grid
(``N = rows * cols``, tokens row-major). Features may depend on the whole clip
(Trace Anything attends across frames; trajectory fields are clip-relative),
so the clip policy (:func:`split_clips`) is part of the cache identity.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from wam4d.configtools import build, to_dict
from wam4d.store.geometry import ClipGeometry


@dataclass
class Clip:
    """Frames of one camera view of one episode, as a teacher sees them."""

    episode: int
    camera: str
    frame_ids: np.ndarray  # [F] int64 dataset frame indices within the episode
    frames: np.ndarray  # [F, H, W, 3] uint8 RGB
    geometry: ClipGeometry | None = None

    def __len__(self) -> int:
        return int(self.frames.shape[0])


class Teacher(ABC):
    """Base class of registered teachers (see ``wam4d.registry.TEACHERS``)."""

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
    """The clip policy: frame ids ``0, s, 2s, ...`` cut into balanced, disjoint clips.

    ``ceil(n / clip_frames)`` consecutive clips whose sizes differ by at most
    one, so that no clip is a tiny remainder. Each id belongs to exactly one clip.
    """
    ids = np.arange(0, length, stride, dtype=np.int64)
    if len(ids) == 0:
        return []
    n_clips = math.ceil(len(ids) / clip_frames)
    return [part for part in np.array_split(ids, n_clips) if len(part)]


def clip_policy(clip_frames: int, stride: int) -> dict[str, Any]:
    """The clip policy as recorded in cache provenance."""
    return {"kind": "balanced_disjoint", "clip_frames": int(clip_frames), "frame_stride": int(stride)}
