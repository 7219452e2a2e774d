"""Fast, fork-safe window reads from a feature cache (what a DataLoader worker holds).

Two strategies, chosen by measurement (results/bench_store/README.md):

- ``auto`` (default): memory-map each episode's shard file and gather the
  requested frames directly. The operating system's page cache keeps whole
  episodes in memory, shared by all workers; no zarr call per window. A shard
  that is not in the regular layout falls back to ``zarr``.
- ``zarr``: read a whole episode through zarr once and keep it in a per-worker
  LRU of at most ``max_bytes``.

Files are opened lazily in the process that reads (after a fork each worker
opens its own); pickling drops open handles.

Nothing is returned from a shard that does not match its checksums: the first
time a process opens a shard it checks every chunk's crc32c and the episode
checksum of the done marker (:meth:`ShardMap.check`; zarr checks the chunks
of the ``zarr`` mode and the marker checksum is compared after). A shard
already verified in this process -- or before a fork, or by :meth:`verify` --
is not read twice while its file stays the same (inode, size, mtime).
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

import numpy as np
import zarr

from wam4d.errors import Wam4dError
from wam4d.store.layout import ArraySpec, feature_key
from wam4d.store.shards import ShardMap, data_checksum, file_signature, from_storage

MODES = ("auto", "zarr")


class CorruptCacheError(Wam4dError):
    """Cached bytes that do not match their checksums: names each episode, array and file.

    Built from one message alone it keeps that message (how a DataLoader worker's error
    is raised again in the main process).
    """

    def __init__(self, path: Path | str, problems: list[tuple[int, str, Path, str]] | None = None):
        if problems is None:
            self.problems = []
            super().__init__(str(path))
            return
        self.problems = sorted(problems)
        eps = sorted({ep for ep, *_ in self.problems})
        lines = [f"  episode {ep}, {key}: {file}: {why}" for ep, key, file, why in self.problems[:10]]
        if len(self.problems) > 10:
            lines.append(f"  ... and {len(self.problems) - 10} more")
        super().__init__(
            f"{path}: corrupt feature cache, episode(s) {', '.join(map(str, eps))} do not match "
            "their stored checksums; nothing was read from them:\n" + "\n".join(lines)
            + f"\nrun `wam4d cache verify {path} --drop-corrupt`, then `wam4d extract --resume` "
            "(same configuration) to rewrite them")


class CacheReader:
    """Reads windows of cached features by dataset frame id."""

    def __init__(self, path: Path, specs: dict[str, ArraySpec], dtype: str,
                 index: dict[int, np.ndarray], *, mode: str = "auto", max_bytes: int = 512 * 2**20,
                 max_open: int = 256, checksums: dict[int, dict[str, str]] | None = None,
                 verified: dict[tuple[str, int], tuple[int, ...]] | None = None):
        if mode not in MODES:
            raise ValueError(f"reader mode {mode!r} is not one of {MODES}")
        self.path = Path(path)
        self.specs = specs
        self.dtype = dtype
        self.index = index  # episode -> dataset frame ids (from done markers)
        self.checksums = {} if checksums is None else checksums  # episode -> {array: checksum}
        self.verified = {} if verified is None else verified  # (array, episode) -> file signature
        self.mode = mode
        self.max_bytes = int(max_bytes)
        self.max_open = int(max_open)
        self._reset()

    def _reset(self) -> None:
        self._pid = os.getpid()
        self._maps: OrderedDict[tuple[str, int], ShardMap | None] = OrderedDict()
        self._episodes: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self._bytes = 0
        self._arrays: dict[str, zarr.Array] = {}

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for k in ("_maps", "_episodes", "_arrays", "_bytes", "_pid"):
            state.pop(k, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._reset()

    @property
    def episodes(self) -> list[int]:
        return sorted(self.index)

    def rows_of(self, ep: int, frame_ids: np.ndarray | list[int]) -> np.ndarray:
        """Row of each dataset frame id in episode ``ep``; KeyError names unknown ids."""
        try:
            fids = self.index[ep]
        except KeyError:
            raise KeyError(f"{self.path}: episode {ep} is not in the cache (no valid done marker "
                           "when this reader was made); finish it with `wam4d extract --resume`"
                           ) from None
        want = np.asarray(frame_ids, dtype=np.int64).reshape(-1)
        rows = np.searchsorted(fids, want)
        ok = rows < len(fids)
        ok[ok] = fids[rows[ok]] == want[ok]
        if not ok.all():
            missing = want[~ok][:8].tolist()
            raise KeyError(f"{self.path}: episode {ep} has no cached features for dataset frame(s) "
                           f"{missing} (cached: {len(fids)} frames, ids {int(fids[0])}..{int(fids[-1])}"
                           f"{'' if len(fids) < 2 else ', step ' + str(int(fids[1] - fids[0]))})")
        return rows

    def read(self, view: str, feature: str, ep: int, frame_ids: np.ndarray | list[int], *,
             raw: bool = False) -> np.ndarray:
        """float32 [len(frame_ids), N, D] features of the given dataset frames.

        ``raw=True`` returns the stored values instead (float16, uint16 bfloat16
        bits or float32): numpy's float16 -> float32 cast costs most of a large
        window's read time, and a GPU does it for free.
        """
        key = feature_key(view, feature)
        if key not in self.specs:
            raise KeyError(f"{self.path}: no feature {feature!r} in view {view!r}")
        stored = self.rows(key, ep, self.rows_of(ep, frame_ids))
        return stored if raw else from_storage(stored, self.dtype)

    def rows(self, key: str, ep: int, rows: np.ndarray) -> np.ndarray:
        """Stored values (storage dtype) of rows ``rows`` of array ``key`` in episode ``ep``."""
        if os.getpid() != self._pid:
            self._reset()
        rows = np.asarray(rows, dtype=np.int64)
        if self.mode == "auto":
            shard = self._map(key, ep)
            if shard is not None:
                return shard.frames(rows)
        return self._episode(key, ep)[rows]

    def verify(self, episodes: list[int], progress=None) -> list[tuple[int, str, Path, str]]:
        """Check every shard of ``episodes`` now (see the module docstring); the problems found."""
        if os.getpid() != self._pid:
            self._reset()
        problems = []
        for ep in episodes:
            for key in self.specs:
                try:
                    if self.mode != "auto" or self._map(key, ep) is None:
                        self._episode(key, ep)
                except CorruptCacheError as err:
                    problems += err.problems
            if progress is not None:
                progress(1)
        return problems

    def _corrupt(self, key: str, ep: int, why: str) -> CorruptCacheError:
        return CorruptCacheError(self.path, [(ep, key, self.specs[key].shard(self.path, ep), why)])

    def _map(self, key: str, ep: int) -> ShardMap | None:
        slot = (key, ep)
        if slot in self._maps:
            self._maps.move_to_end(slot)
            return self._maps[slot]
        spec = self.specs[key]
        try:
            shard = ShardMap.open(spec.shard(self.path, ep), dtype=spec.storage_dtype,
                                  frame_shape=spec.frame_shape, chunk_frames=spec.chunk_frames,
                                  shard_frames=spec.shard_frames)
        except FileNotFoundError:
            raise self._corrupt(key, ep, "missing (the episode has a done marker but no shard "
                                "file)") from None
        if shard is not None and self.verified.get(slot) != shard.signature:
            problem = shard.check(self.checksums.get(ep, {}).get(key))
            if problem is not None:
                shard.close()
                raise self._corrupt(key, ep, problem)
            self.verified[slot] = shard.signature
        self._maps[slot] = shard
        while len(self._maps) > self.max_open:
            _, old = self._maps.popitem(last=False)
            if old is not None:
                old.close()
        return shard

    def _episode(self, key: str, ep: int) -> np.ndarray:
        slot = (key, ep)
        if slot in self._episodes:
            self._episodes.move_to_end(slot)
            return self._episodes[slot]
        if key not in self._arrays:
            self._arrays[key] = zarr.open_array(str(self.specs[key].directory(self.path)), mode="r",
                                                zarr_format=3)
        spec, file = self.specs[key], self.specs[key].shard(self.path, ep)
        try:
            before = file_signature(file.stat())
            data = self._arrays[key][ep, : len(self.index[ep])]
        except FileNotFoundError:
            raise self._corrupt(key, ep, "missing (the episode has a done marker but no shard "
                                "file)") from None
        except Exception as err:  # zarr raises ValueError (checksum) or others on damaged shards
            raise self._corrupt(key, ep, f"{type(err).__name__}: {str(err)[:160]}") from None
        if self.verified.get(slot) != before:
            expected = self.checksums.get(ep, {}).get(key)
            got = data_checksum(data, spec.chunk_frames, spec.fill)
            if expected is not None and got != expected:
                raise self._corrupt(key, ep, f"episode checksum {got} != {expected} recorded in the "
                                    "done marker (the data changed after it was marked done)")
            self.verified[slot] = before
        self._episodes[slot] = data
        self._bytes += data.nbytes
        while self._bytes > self.max_bytes and len(self._episodes) > 1:
            _, old = self._episodes.popitem(last=False)
            self._bytes -= old.nbytes
        return data

    def close(self) -> None:
        for shard in self._maps.values():
            if shard is not None:
                shard.close()
        self._reset()
