"""Online alignment targets: the teacher runs inside the training step.

The teacher is rebuilt from the cache's recorded fingerprint (name + config,
via ``wam4d.registry.TEACHERS``) and must reproduce that fingerprint. For each
window it encodes exactly the clip the cache used for those frames (the clip
index and clip frame ids come from the cache's own record), decoded by the
extract stage's :class:`~wam4d.extract.clips.DatasetSource`, and takes the
window's frames out of the clip's features. Windows of one clip in a batch
share one teacher call. Online and cached targets therefore agree to the
cache's storage precision.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from wam4d.errors import Wam4dError
from wam4d.extract.teacher import Teacher
from wam4d.registry import TEACHERS
from wam4d.store.identity import canonical, diff


def rebuild_teacher(recorded: dict[str, Any], has_geometry: bool, where: str = "train (online)") -> Teacher:
    """The teacher a cache was built with, from its recorded fingerprint (checked); ``where``
    names the caller in errors."""
    if not isinstance(recorded, dict) or "name" not in recorded:
        raise Wam4dError(f"{where}: the cache provenance records no teacher fingerprint "
                         f"({recorded!r}); re-extract the cache with this wam4d")
    teacher = TEACHERS.get(recorded["name"]).from_args(recorded.get("config") or {})
    teacher = teacher.resolve(has_geometry=has_geometry)
    problems = diff(canonical(teacher.fingerprint()), canonical(recorded), "teacher")
    if problems:
        lines = "; ".join(f"{k}: cache {a!r}, here {b!r}" for k, b, a in problems[:6])
        raise Wam4dError(f"{where}: the rebuilt teacher {recorded['name']} does not reproduce "
                         f"the cache's fingerprint ({lines}); install the versions the cache was "
                         "built with or re-extract the cache")
    return teacher


class OnlineTargets:
    """Teacher tokens for a batch of windows, computed now (see the module docstring)."""

    def __init__(self, teacher: Teacher, source: Any, cache: Any, view: str, feature: str):
        self.teacher = teacher
        self.source = source
        self.cache = cache
        self.view = view
        self.feature = feature
        self._clips: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    @classmethod
    def from_parts(cls, parts: Any, device: torch.device | None = None) -> OnlineTargets:
        from wam4d.extract.clips import DatasetSource

        source = DatasetSource(parts.info.root, parts.cfg.video_backend)
        teacher = rebuild_teacher(parts.cache.provenance.get("teacher"), source.has_geometry)
        return cls(teacher, source, parts.cache, parts.view, parts.feature)

    def clip_frames(self, ep: int, frame_ids: np.ndarray) -> tuple[int, np.ndarray]:
        """(clip index, all frame ids of that clip) for the frames of one window."""
        if ep not in self._clips:
            self._clips[ep] = (self.cache.frame_ids(ep), self.cache.clip_ids(ep))
        ids, clips = self._clips[ep]
        rows = np.searchsorted(ids, frame_ids)
        ok = (rows < len(ids)) & (ids[np.minimum(rows, len(ids) - 1)] == frame_ids)
        if not ok.all():
            raise Wam4dError(f"train (online): episode {ep} frames {frame_ids[~ok].tolist()} are not "
                             "in the cache's clip record; windows must use cached frames")
        clip = np.unique(clips[rows])
        if len(clip) != 1:
            raise Wam4dError(f"train (online): window {frame_ids.tolist()} of episode {ep} crosses "
                             f"teacher clips {clip.tolist()}")
        return int(clip[0]), ids[clips == clip[0]]

    def targets(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, int]:
        """Teacher tokens [B, F, N_teacher, D] float32 of a loader batch, and the teacher calls."""
        z, calls = self.targets_for(batch["episode"].cpu().numpy(), batch["frame_ids"].cpu().numpy())
        return z.to(batch["frames"].device), calls

    def targets_for(self, episodes: np.ndarray, frame_ids: np.ndarray) -> tuple[torch.Tensor, int]:
        """Teacher tokens of windows given by episode [B] and dataset frame ids [B, F]."""
        out: list[np.ndarray] = []
        encoded: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        for ep, ids in zip(np.asarray(episodes).tolist(), np.asarray(frame_ids), strict=True):
            c, clip_ids = self.clip_frames(ep, ids)
            if (ep, c) not in encoded:
                clip = self.source.clip(ep, self.view, clip_ids, geometry=self.teacher.needs_geometry)
                with torch.no_grad():
                    feats = self.teacher.encode(clip)[self.feature]
                encoded[(ep, c)] = (clip_ids, np.asarray(feats, dtype=np.float32))
            clip_ids, feats = encoded[(ep, c)]
            out.append(feats[np.searchsorted(clip_ids, ids)])
        return torch.from_numpy(np.stack(out)), len(encoded)
