"""Clips as every teacher sees them: an episode's frames plus the sidecar's geometry.

:func:`read_clip` builds a :class:`~wam4d.extract.teacher.Clip` from a
:class:`~wam4d.store.episodes.DatasetSource` (with the clip times of a
recorded clip policy: the job, online training and the probes pass the
cache's, so every rebuilt clip is the cached one); :func:`build_clip` is the
one-call form the trainer's online mode and the probes use, and
:func:`clip_of_frame` recovers, from a cache's recorded clip policy, which
frames formed the clip of a given frame -- so that online targets are computed
on exactly the clip the cache used.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from wam4d.errors import Wam4dError
from wam4d.extract.teacher import Clip, clip_times, plan_clips
from wam4d.store.episodes import DatasetSource


def read_clip(source: DatasetSource, episode: int, key: str, frame_ids: np.ndarray, *,
              geometry: bool, policy: dict[str, Any] | None = None) -> Clip:
    """The teacher clip of ``frame_ids`` of one episode and camera of ``source``; a recorded
    clip ``policy`` gives the frames their clip times (else ``i / (F - 1)``)."""
    ids = np.asarray(frame_ids, dtype=np.int64)
    if episode >= source.num_episodes or ids.max(initial=0) >= source.episode_lengths[episode]:
        raise Wam4dError(f"{source.root}: episode {episode} frames {ids.tolist()[:4]}... do not exist")
    geom = source.geometry(episode, key, ids) if geometry else None
    times = None if policy is None else clip_times(policy, source.episode_lengths[episode], ids)
    return Clip(episode=episode, camera=key, frame_ids=ids, frames=source.frames(episode, key, ids),
                geometry=geom, times=times)


def build_clip(dataset_root: str | Path, episode: int, camera_key: str, frame_ids: np.ndarray,
               video_backend: str = "pyav", geometry: bool | None = None) -> Clip:
    """The clip of ``frame_ids`` of one episode and camera (with sidecar geometry when present,
    unless ``geometry`` says otherwise)."""
    src = DatasetSource(dataset_root, video_backend)
    src.check_cameras([camera_key])
    return read_clip(src, episode, camera_key, frame_ids,
                     geometry=src.has_geometry if geometry is None else geometry)


def clip_of_frame(clip_policy: dict[str, Any], episode_length: int, frame_id: int) -> tuple[int, np.ndarray]:
    """(clip index, frame ids) of the clip that holds ``frame_id`` under a recorded clip policy."""
    clips = plan_clips(clip_policy, episode_length)
    for i, ids in enumerate(clips):
        if ids[0] <= frame_id <= ids[-1] and frame_id in ids:
            return i, ids
    raise KeyError(f"frame {frame_id} is not in any clip of an episode of {episode_length} frames "
                   f"(clip policy {clip_policy}); with frame_stride > 1 (or a subsampling policy) only some "
                   "frames are cached")
