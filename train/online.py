"""Online alignment targets: the teacher runs inside the training step.

The teacher is rebuilt from the arguments the cache records for it
(``provenance.teacher.args``, via ``wam4d.extract.TEACHERS``) and must
reproduce the rest of the recorded fingerprint (versions, sizes, precision,
weights sha256). A weights file that moved since extraction is given as
``train.teacher_weights``; it is used only if its sha256 is the recorded one.
For each window the teacher encodes exactly the clip the cache used for those
frames (the clip index and clip frame ids come from the cache's own record,
the frames' clip times from its recorded clip policy), decoded by
:class:`~wam4d.store.episodes.DatasetSource`, and the window's frames are
taken out of the clip's features. Windows of one clip in a batch share one
teacher call. Online and cached targets therefore
agree to the cache's storage precision.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from wam4d.configtools import ConfigError
from wam4d.errors import Wam4dError
from wam4d.extract import TEACHERS
from wam4d.extract.clips import read_clip
from wam4d.extract.teacher import Teacher, check_policy
from wam4d.progress import get_logger
from wam4d.store.identity import canonical, diff

log = get_logger("wam4d.train.online")

MOVED_HINT = ("give its new path with --train.teacher_weights=PATH (or extract.teacher_args.weights, "
              "or bench.teacher_weights for `wam4d bench cost`)")


def recorded_args(recorded: Any, where: str) -> tuple[str, dict[str, Any]]:
    """(teacher name, recorded arguments) of a cache's teacher record, or a clear error."""
    if not isinstance(recorded, dict) or "name" not in recorded:
        raise Wam4dError(f"{where}: the cache provenance records no teacher "
                         f"fingerprint ({recorded!r}); re-extract the cache with this wam4d")
    if not isinstance(recorded.get("args"), dict):
        raise Wam4dError(
            f"{where}: the cache records no arguments for its teacher "
            f"{recorded['name']} (it was written by an older wam4d), so online mode cannot rebuild "
            "the teacher. Re-extract it with this wam4d (`wam4d extract --overwrite` with the same "
            "extract options), or train on it as it is with --train.mode=cached")
    return str(recorded["name"]), dict(recorded["args"])


def _weights_path(args: dict[str, Any], given: str, where: str) -> str:
    """The weights file to load: ``given`` (a moved file) or the recorded one; it must exist."""
    recorded = args.get("weights")
    if not isinstance(recorded, str) or not recorded:
        if given:
            log.warning("train.teacher_weights %s is not used: the cache's teacher reads no "
                        "weights file", given)
        return ""
    path = str(Path(given).absolute()) if given else recorded
    if not Path(path).is_file():
        origin = "given as train.teacher_weights" if given else f"recorded in the cache {where}"
        raise Wam4dError(f"teacher weights {path} ({origin}) do not exist; if the "
                         f"file moved, {MOVED_HINT}")
    return path


def rebuild_teacher(recorded: Any, has_geometry: bool, weights: str = "",
                    where: str = "the cache") -> Teacher:
    """The teacher a cache was built with, from its recorded arguments (fingerprint checked).

    ``weights`` replaces the recorded weights path (a moved file); nothing is
    loaded here, and the file's sha256 must be the recorded one.
    """
    name, args = recorded_args(recorded, where)
    path = _weights_path(args, weights, where)
    if path:
        args["weights"] = path
    try:
        teacher = TEACHERS.get(name).from_args(args).resolve(has_geometry=has_geometry)
    except ConfigError as err:
        raise Wam4dError(f"{where}: the recorded arguments of teacher {name} do "
                         f"not build it with this wam4d ({err}); re-extract the cache") from None
    fingerprint = teacher.fingerprint()
    if path:
        _check_hash(fingerprint, recorded, path)
    here, want = canonical(fingerprint), canonical(recorded)
    if path:
        here["args"]["weights"] = want["args"]["weights"]  # the path may move, the content may not
    problems = diff(here, want, "teacher")
    if problems:
        lines = "; ".join(f"{k}: cache {a!r}, here {b!r}" for k, b, a in problems[:6])
        raise Wam4dError(f"{where}: the rebuilt teacher {name} does not reproduce "
                         f"the cache's fingerprint ({lines}); install the versions the cache was "
                         "built with or re-extract the cache")
    return teacher


def _check_hash(here: dict[str, Any], want: dict[str, Any], path: str) -> None:
    """Refuse a weights file whose sha256 is not the one the cache records."""
    have, cache = (fp["weights"].get("sha256") if isinstance(fp.get("weights"), dict) else None
                   for fp in (here, want))
    if have != cache:
        raise Wam4dError(
            f"teacher weights {path} have sha256 {have}, but the cache was "
            f"extracted with weights of sha256 {cache} ({want['args']['weights']}); the file is "
            "not loaded. Give the file the cache was built with, or re-extract the cache with "
            "these weights")


class OnlineTargets:
    """Teacher tokens for a batch of windows, computed now (see the module docstring)."""

    def __init__(self, teacher: Teacher, source: Any, cache: Any, view: str, feature: str):
        self.teacher = teacher
        self.source = source
        self.cache = cache
        self.view = view
        self.feature = feature
        self.policy = (cache.provenance.get("preprocessing") or {}).get("clip_policy") or {}
        check_policy(self.policy.get("kind"), f"{getattr(cache, 'path', 'the cache')}: recorded clip policy")
        self._clips: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    @classmethod
    def from_parts(cls, parts: Any, device: torch.device | None = None) -> OnlineTargets:
        source = parts.source  # the run's reader of the dataset (build_run)
        teacher = rebuild_teacher(parts.cache.provenance.get("teacher"), source.has_geometry,
                                  parts.cfg.teacher_weights, str(parts.cfg.cache))
        return cls(teacher, source, parts.cache, parts.view, parts.feature)

    def clip_frames(self, ep: int, frame_ids: np.ndarray) -> tuple[int, np.ndarray]:
        """(clip index, all frame ids of that clip) for the frames of one window."""
        if ep not in self._clips:
            self._clips[ep] = (self.cache.frame_ids(ep), self.cache.clip_ids(ep))
        ids, clips = self._clips[ep]
        rows = np.searchsorted(ids, frame_ids)
        ok = (rows < len(ids)) & (ids[np.minimum(rows, len(ids) - 1)] == frame_ids)
        if not ok.all():
            raise Wam4dError(f"episode {ep}: frames {frame_ids[~ok].tolist()} are not in the cache's "
                             "clip record; online-mode windows must use cached frames")
        clip = np.unique(clips[rows])
        if len(clip) != 1:
            raise Wam4dError(f"episode {ep}: window {frame_ids.tolist()} crosses teacher clips "
                             f"{clip.tolist()}")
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
                clip = read_clip(self.source, ep, self.view, clip_ids,
                                 geometry=self.teacher.needs_geometry, policy=self.policy)
                with torch.no_grad():
                    feats = self.teacher.encode(clip)[self.feature]
                encoded[(ep, c)] = (clip_ids, np.asarray(feats, dtype=np.float32))
            clip_ids, feats = encoded[(ep, c)]
            out.append(feats[np.searchsorted(clip_ids, ids)])
        return torch.from_numpy(np.stack(out)), len(encoded)
