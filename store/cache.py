"""The chunked zarr feature cache: teacher features per (view, feature, episode), crash-safe.

One cache is one zarr v3 group (layout in store/README.md, measurements in
results/bench_store/README.md).
``FeatureCache.create`` lays out every array once, from dataset metadata;
writers then own disjoint episodes (one shard file per array and episode) and
finish each with a done marker written atomically after the data. Readers
index episodes from markers only: unwritten regions read back as zeros in
zarr, so completeness never comes from the data.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec

from wam4d.errors import Wam4dError
from wam4d.progress import bar
from wam4d.store import episode_locks
from wam4d.store import layout as L
from wam4d.store.identity import CacheMismatchError, canonical, diff, fingerprint
from wam4d.store.reader import CacheReader, CorruptCacheError
from wam4d.store.shards import (
    PARTIAL_SUFFIX,
    NonFiniteError,
    ShardJob,
    file_signature,
    fsync_dir,
    remove_partials,
    to_storage,
    write_shards,
)

__all__ = ["CacheMismatchError", "FeatureCache"]


class FeatureCache:
    """A feature cache on disk; see the module docstring and store/README.md."""

    def __init__(self, path: Path, meta: dict[str, Any], *, fsync: bool = True):
        self.path = path
        self._meta = meta
        self.fsync = fsync
        self.specs = {k: L.ArraySpec.from_dict(k, d) for k, d in meta["arrays"].items()}
        self._reader: CacheReader | None = None
        self._verified: dict[tuple[str, int], tuple[int, ...]] = {}  # shared by its readers

    # ------------------------------------------------------------------ creation
    @classmethod
    def create(cls, path: str | Path, *, provenance: dict[str, Any], views: dict[str, dict[str, int]],
               grids: dict[str, tuple[int, int]], episode_lengths: list[int], dtype: str = "float16",
               chunk_mib: float = 1.0, fsync: bool = True) -> FeatureCache:
        """Lay out a new cache, or open the existing one at ``path`` if it has the same identity.

        An existing cache with another provenance or layout raises
        :class:`CacheMismatchError` naming the differing fields.
        """
        path = Path(path)
        layout = L.check_layout(path, views, grids, episode_lengths, dtype, chunk_mib)
        prov = canonical(provenance)
        if not isinstance(prov, dict):
            raise Wam4dError(f"{path}: provenance must be a dict, got {type(provenance).__name__}")
        fp = fingerprint(prov, layout)
        if not _is_cache(path):
            occupied = path.exists() and any(path.iterdir())
            # a concurrent creator may have renamed its finished cache into place since the check
            if occupied and not _is_cache(path):
                raise Wam4dError(f"{path}: exists and is not a feature cache; remove it or choose "
                                 "another output path")
        if not _is_cache(path):
            max_frames = max(layout["episode_lengths"])
            specs = L.plan_arrays(views, grids, max_frames, dtype, chunk_mib)
            meta = {"schema": L.SCHEMA, "fingerprint": fp, "provenance": prov, "layout": layout,
                    "max_frames": max_frames, "arrays": {k: s.to_dict() for k, s in specs.items()},
                    "created_utc": _now()}
            _build(path, meta, specs, len(layout["episode_lengths"]))
        cache = cls.open(path, fsync=fsync)
        problems = diff(cache.provenance, prov) + diff(cache._meta["layout"], layout, "layout")
        if problems:
            raise CacheMismatchError(str(path), problems)
        return cache

    @classmethod
    def open(cls, path: str | Path, expect_fingerprint: str | None = None, *,
             expect_provenance: dict[str, Any] | None = None, fsync: bool = True) -> FeatureCache:
        """Open an existing cache; refuse one whose identity differs from the expectation.

        ``expect_provenance`` (possibly partial: only its keys are compared)
        names the differing fields; ``expect_fingerprint`` alone can only say
        that something differs.
        """
        path = Path(path)
        if not _is_cache(path):
            raise Wam4dError(f"{path}: no feature cache here; build it with `wam4d extract`")
        root = zarr.open_group(str(path), mode="r", zarr_format=3)
        meta = dict(root.attrs[L.ROOT_ATTR])
        if meta.get("schema") != L.SCHEMA:
            raise CacheMismatchError(str(path), [("schema", meta.get("schema"), L.SCHEMA)])
        cache = cls(path, meta, fsync=fsync)
        if expect_provenance is not None:
            problems = diff(cache.provenance, canonical(expect_provenance), subset=True)
            if problems:
                raise CacheMismatchError(str(path), problems)
        if expect_fingerprint is not None and expect_fingerprint != cache.fingerprint:
            raise CacheMismatchError(
                str(path), [], f"fingerprint {cache.fingerprint} != expected {expect_fingerprint}; "
                f"cache teacher: {_summary(cache.provenance.get('teacher'))}; pass the expected "
                "provenance (expect_provenance=...) to see which field differs")
        return cache

    # ------------------------------------------------------------------ description
    @property
    def fingerprint(self) -> str:
        return str(self._meta["fingerprint"])

    @property
    def provenance(self) -> dict[str, Any]:
        return self._meta["provenance"]

    @property
    def layout(self) -> dict[str, Any]:
        return self._meta["layout"]

    @property
    def dtype(self) -> str:
        return str(self.layout["dtype"])

    @property
    def views(self) -> list[str]:
        return list(self.layout["views"])

    def features(self, view: str) -> dict[str, int]:
        return {k: int(v) for k, v in self._view(view)["features"].items()}

    def grid(self, view: str) -> tuple[int, int]:
        rows, cols = self._view(view)["grid"]
        return int(rows), int(cols)

    @property
    def num_episodes(self) -> int:
        return len(self.layout["episode_lengths"])

    def episode_length(self, ep: int) -> int:
        return int(self.layout["episode_lengths"][self._check_ep(ep)])

    def spec(self, view: str, feature: str) -> L.ArraySpec:
        if feature not in self.features(view):
            raise KeyError(f"{self.path}: view {view!r} has no feature {feature!r} "
                           f"(has {sorted(self.features(view))})")
        return self.specs[L.feature_key(view, feature)]

    def array(self, key: str) -> zarr.Array:
        """The zarr array behind a spec key (generic, slower access path)."""
        return zarr.open_array(str(self.specs[key].directory(self.path)), mode="r", zarr_format=3)

    def _view(self, view: str) -> dict[str, Any]:
        try:
            return self.layout["views"][view]
        except KeyError:
            raise KeyError(f"{self.path}: no view {view!r} in the cache (views: {self.views})") from None

    def _check_ep(self, ep: int) -> int:
        if not 0 <= int(ep) < self.num_episodes:
            raise KeyError(f"{self.path}: episode {ep} out of range (the cache holds episodes "
                           f"0..{self.num_episodes - 1})")
        return int(ep)

    # ------------------------------------------------------------------ markers
    def marker_path(self, ep: int) -> Path:
        return self.path / L.DONE_GROUP / f"episode_{int(ep):06d}" / "zarr.json"

    def marker(self, ep: int) -> dict[str, Any] | None:
        """The done marker of ``ep`` as written (None when absent or unreadable)."""
        try:
            return json.loads(self.marker_path(ep).read_text())["attributes"][L.MARKER_ATTR]
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def _valid(self, ep: int, m: dict[str, Any] | None) -> bool:
        return (m is not None and m.get("fingerprint") == self.fingerprint
                and m.get("frames") == self.episode_length(ep))

    def is_done(self, ep: int) -> bool:
        return self._valid(ep, self.marker(self._check_ep(ep)))

    def done_markers(self) -> dict[int, dict[str, Any]]:
        """Valid markers by episode (one directory scan; other writers' progress included)."""
        out = {}
        done_dir = self.path / L.DONE_GROUP
        for name in sorted(os.listdir(done_dir)):
            if name.startswith("episode_") and name[8:].isdigit():
                ep = int(name[8:])
                if ep < self.num_episodes:
                    m = self.marker(ep)
                    if self._valid(ep, m):
                        out[ep] = m
        return out

    def done_episodes(self) -> list[int]:
        return sorted(self.done_markers())

    def missing_episodes(self, rank: int = 0, world: int = 1) -> list[int]:
        """Episodes without a valid marker (only ``ep % world == rank`` when sharding writers)."""
        done = set(self.done_markers())
        return [e for e in range(self.num_episodes) if e % world == rank and e not in done]

    def check_covers(self, name: str | Path, dataset: str | Path, episode_lengths: list[int],
                     view: str, episodes: list[int]) -> None:
        """Refuse this cache (``train.cache`` ``name``) for a dataset (at ``dataset``, of
        ``episode_lengths``) when it was extracted from other episode lengths, has no ``view`` or
        lacks one of ``episodes``."""
        lengths = self.provenance.get("dataset", {}).get("episode_lengths")
        if lengths is not None and list(lengths) != list(episode_lengths):
            raise Wam4dError(f"train.cache: {name} was extracted from a dataset with episode "
                             f"lengths {list(lengths)[:6]}..., but {dataset} has "
                             f"{episode_lengths[:6]}...; re-run `wam4d extract` on this dataset")
        if view not in self.views:
            raise Wam4dError(f"train.cache: {name} has no features for camera {view!r} "
                             f"(views: {', '.join(self.views)}); set train.camera or extract that view")
        done = set(self.done_episodes())
        if missing := [e for e in episodes if e not in done]:
            raise Wam4dError(f"train.cache: {name} lacks episode(s) {missing[:10]} that the "
                             f"train/val split needs ({len(missing)} missing); finish it with "
                             "`wam4d extract --resume`")

    def _write_marker(self, ep: int, marker: dict[str, Any]) -> None:
        path = self.marker_path(ep)
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = {"zarr_format": 3, "node_type": "group", "attributes": {L.MARKER_ATTR: marker}}
        tmp = path.with_name(f"zarr.json.{uuid.uuid4().hex}{PARTIAL_SUFFIX}")
        with open(tmp, "w") as fh:
            fh.write(json.dumps(doc, separators=(",", ":")))
            if self.fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
        if self.fsync:
            fsync_dir(path.parent)

    def drop_marker(self, ep: int) -> None:
        """Un-mark ``ep`` (its data is then rewritten by the next resume)."""
        path = self.marker_path(ep)
        if path.exists():
            path.unlink()
            if self.fsync:
                fsync_dir(path.parent)

    def cleanup(self, ep: int) -> list[Path]:
        """Remove stray partial files of ``ep`` (an interrupted write); only its owner may call this."""
        dirs = [s.shard(self.path, ep).parent for s in self.specs.values()]
        dirs.append(self.marker_path(ep).parent)
        return [p for d in dirs for p in remove_partials(d)]

    # ------------------------------------------------------------------ writing
    def write_episode(self, ep: int, features: dict[str, dict[str, np.ndarray]],
                      frame_ids: np.ndarray, clip_ids: np.ndarray) -> None:
        """Validate, write and mark one episode (its writer must own it exclusively).

        Everything is checked before anything is written; the marker comes last,
        after the shard files are renamed into place (and fsynced unless disabled).
        The episode's claim (:mod:`wam4d.store.episode_locks`) is held throughout: an episode
        another process is writing is refused.
        """
        ep = self._check_ep(ep)
        where = f"{self.path}: episode {ep}"
        n = self.episode_length(ep)
        fids, cids = _check_ids(where, n, frame_ids, clip_ids)
        if set(features) != set(self.views):
            raise Wam4dError(f"{where}: got views {sorted(features)}, the cache has {sorted(self.views)}")
        jobs, inputs, names = [], [], []
        for view in self.views:
            want = self.features(view)
            if set(features[view]) != set(want):
                raise Wam4dError(f"{where}, view {view!r}: got features {sorted(features[view])}, "
                                 f"the cache has {sorted(want)}")
            for name in want:
                spec = self.spec(view, name)
                label = f"{where}, view {view!r}, feature {name!r}"
                values = _check_values(label, features[view][name], (n, *spec.frame_shape), self.dtype)
                jobs.append(ShardJob(spec.shard(self.path, ep), to_storage(values, self.dtype),
                                     spec.chunk_frames, spec.shard_frames, spec.fill, check=self.dtype))
                inputs.append(values)
                names.append((label, spec.key))
        with episode_locks.required(self.path, ep):
            self.drop_marker(ep)
            self.cleanup(ep)
            try:
                sums = write_shards(jobs, fsync=self.fsync)
            except NonFiniteError as err:
                raise _nonfinite(names[err.job][0], inputs[err.job], err) from None
            if self.fsync:
                for job in jobs:
                    fsync_dir(job.path.parent)
            self._write_marker(ep, {"episode": ep, "frames": n, "fingerprint": self.fingerprint,
                                    "frame_ids": fids.tolist(), "clip_ids": cids.tolist(),
                                    "checksums": dict(zip([k for _, k in names], sums, strict=True)),
                                    "time_utc": _now()})

    # ------------------------------------------------------------------ reading
    def reader(self, mode: str = "auto", max_bytes: int = 512 * 2**20) -> CacheReader:
        """A fork-safe reader over the episodes done now (see :class:`CacheReader`)."""
        markers = self.done_markers()
        index = {ep: np.asarray(m["frame_ids"], dtype=np.int64) for ep, m in markers.items()}
        return CacheReader(self.path, self.specs, self.dtype, index, mode=mode, max_bytes=max_bytes,
                           checksums={ep: m.get("checksums", {}) for ep, m in markers.items()},
                           verified=self._verified)

    def verify_shards(self, episodes: list[int], progress=None) -> list[tuple[int, str, Path, str]]:
        """Check the checksums of every shard of ``episodes`` (done ones) now; the problems.

        The readers this cache makes later do not read a verified shard again.
        """
        return self.reader().verify(episodes, progress)

    def verify_shared(self, episodes: list[int], rank: int = 0, world: int = 1,
                      gather: Callable[[list], list[list]] | None = None) -> None:
        """Check every shard of ``episodes`` before a job reads them, or raise
        :class:`~wam4d.store.reader.CorruptCacheError` naming each damaged one.

        The ``world`` processes of one job share the work: this one (``rank``) checks every
        ``world``-th episode, ``gather`` hands each process every process's problems, and with
        none the shards of all ``episodes`` count as verified (:meth:`trust_shards`); this
        process's readers do not read them again unless their files change.
        """
        mine = sorted(episodes)[rank::world]
        with bar(total=len(mine), desc="verify cache", unit="ep") as progress:
            problems = self.verify_shards(mine, progress.update)
        if world > 1 and gather is not None:
            problems = [p for part in gather(problems) for p in part]
            if not problems:
                self.trust_shards(sorted(episodes))
        if problems:
            raise CorruptCacheError(self.path, problems)

    def trust_shards(self, episodes: list[int]) -> None:
        """Count the shards of ``episodes`` as verified as they are now (another process just
        verified them: ranks of one job share the work)."""
        for ep in episodes:
            for key, spec in self.specs.items():
                self._verified[(key, ep)] = file_signature(spec.shard(self.path, ep).stat())

    def _shared_reader(self) -> CacheReader:
        if self._reader is None:
            self._reader = CacheReader(self.path, self.specs, self.dtype, {}, mode="auto",
                                       verified=self._verified)
        return self._reader

    def _ensure_indexed(self, ep: int) -> CacheReader:
        r = self._shared_reader()
        ep = self._check_ep(ep)
        if ep not in r.index:
            m = self.marker(ep)
            if not self._valid(ep, m):
                raise KeyError(f"{self.path}: episode {ep} is not in the cache (no valid done marker); "
                               "finish it with `wam4d extract --resume`")
            r.index[ep] = np.asarray(m["frame_ids"], dtype=np.int64)
            r.checksums[ep] = m.get("checksums", {})
        return r

    def frame_ids(self, ep: int) -> np.ndarray:
        """Dataset frame ids of the cached frames of ``ep`` (int64 [F])."""
        return self._ensure_indexed(ep).index[ep].copy()

    def clip_ids(self, ep: int) -> np.ndarray:
        """Teacher clip index of each cached frame of ``ep`` (int32 [F])."""
        self._ensure_indexed(ep)
        return np.asarray(self.marker(ep)["clip_ids"], dtype=np.int32)

    def read(self, view: str, feature: str, ep: int, frame_ids: np.ndarray | list[int], *,
             raw: bool = False) -> np.ndarray:
        """Features of dataset frames ``frame_ids`` of ``ep``: float32 [len(frame_ids), N, D]
        (``raw=True``: the stored dtype, see :meth:`CacheReader.read`)."""
        self.spec(view, feature)
        return self._ensure_indexed(ep).read(view, feature, ep, frame_ids, raw=raw)

    def size_on_disk(self) -> int:
        return sum(p.stat().st_size for p in self.path.rglob("*") if p.is_file())




# ---------------------------------------------------------------------- helpers
def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _summary(value: Any) -> str:
    text = json.dumps(value, sort_keys=True, default=str)
    return text if len(text) < 200 else text[:197] + "..."


def _is_cache(path: Path) -> bool:
    try:
        doc = json.loads((path / "zarr.json").read_text())
    except (OSError, ValueError):
        return False
    return L.ROOT_ATTR in doc.get("attributes", {})


def _build(path: Path, meta: dict[str, Any], specs: dict[str, L.ArraySpec], episodes: int) -> None:
    """Write the empty hierarchy under a temporary name, then rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{uuid.uuid4().hex}{PARTIAL_SUFFIX}")
    root = zarr.open_group(str(tmp), mode="w", zarr_format=3)
    root.create_group(L.DONE_GROUP)
    for view, info in meta["layout"]["views"].items():
        root.require_group(L.VIEWS_GROUP).create_group(view).attrs.update(info)
    for spec in specs.values():
        frame = spec.frame_shape
        arr = root.create_array(spec.key, shape=(episodes, meta["max_frames"], *frame),
                                dtype=spec.storage_dtype, shards=(1, spec.shard_frames, *frame),
                                chunks=(1, spec.chunk_frames, *frame), compressors=[Crc32cCodec()],
                                fill_value=spec.fill)
        arr.attrs.update({"dtype": spec.dtype})
    root.attrs[L.ROOT_ATTR] = meta
    try:
        os.rename(tmp, path)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        if not _is_cache(path):  # not a lost race with another creator: a real error
            raise


def _check_ids(where: str, n: int, frame_ids: np.ndarray, clip_ids: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    fids, cids = np.asarray(frame_ids), np.asarray(clip_ids)
    for name, a in (("frame_ids", fids), ("clip_ids", cids)):
        if a.shape != (n,) or a.dtype.kind not in "iu":
            raise Wam4dError(f"{where}: {name} must be integers of shape ({n},), got "
                             f"{a.dtype} {a.shape}")
    if n and (fids.min() < 0 or np.any(np.diff(fids) <= 0)):
        raise Wam4dError(f"{where}: frame_ids must be non-negative and strictly increasing, got "
                         f"{fids[:10].tolist()}...")
    return fids.astype(np.int64), cids.astype(np.int32)


def _check_values(where: str, values: np.ndarray, shape: tuple[int, ...], dtype: str) -> np.ndarray:
    values = np.asarray(values)
    if values.shape != shape:
        raise Wam4dError(f"{where}: shape {values.shape}, expected {shape} (frames, tokens, dim); "
                         "episode not written")
    ok = values.dtype.kind == "f" or (values.dtype == np.uint16 and dtype == "bfloat16")
    if not ok and values.dtype.name != "bfloat16":
        raise Wam4dError(f"{where}: dtype {values.dtype} is not a float array"
                         f"{' or uint16 bfloat16 bit patterns' if dtype == 'bfloat16' else ''}; "
                         "episode not written")
    return values


def _nonfinite(where: str, values: np.ndarray, err: NonFiniteError) -> Wam4dError:
    frame, token, dim = np.unravel_index(err.first, values.shape)
    overflow = values.dtype.kind == "f" and bool(np.isfinite(values.reshape(-1)[err.first]))
    beyond = " (beyond the float16 range ±65504 after conversion)" if overflow else ""
    return Wam4dError(f"{where}: {err.count} non-finite values{beyond}, first at frame {frame}, "
                      f"token {token}, dim {dim}; episode not written")
