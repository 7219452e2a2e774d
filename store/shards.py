"""One zarr v3 shard per (array, episode): a direct encoder and a memory-mapped decoder.

The cache's feature arrays use a fixed, simple codec chain (``sharding_indexed``
with inner chunks ``bytes`` (little endian) + ``crc32c``, index ``bytes`` +
``crc32c`` at the end of the shard). For that chain a shard file is

    chunk_0 | crc_0 | chunk_1 | crc_1 | ... | index [n, 2] uint64 | crc(index)

with chunks along the frame axis only, so an episode's frames lie contiguously
in the file. Encoding it here (chunk views written as they are, checksums
computed while a thread checks and writes) runs several times faster than
zarr-python's generic write path (results/bench_store/README.md); zarr itself reads the
files back, and the bytes equal what zarr writes (tested). Reading by
memory map skips zarr's per-call overhead for training windows; ``verify`` and
any irregular shard go through zarr.

``google_crc32c`` is zarr's own checksum implementation (its ``crc32c`` codec
uses it; zarr 3 requires it), hardware accelerated.
"""

from __future__ import annotations

import mmap
import os
import queue
import struct
import sys
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import google_crc32c
import numpy as np

EMPTY = np.uint64(2**64 - 1)
PARTIAL_SUFFIX = ".partial"
_CRC = struct.Struct("<I")

# Storage dtypes and the bit mask of an all-ones exponent (Inf/NaN) for each float kind.
_EXPONENT_MASK = {"float16": (np.uint16, 0x7C00), "bfloat16": (np.uint16, 0x7F80),
                  "float32": (np.uint32, 0x7F800000)}
STORAGE_DTYPE = {"float16": np.dtype("<f2"), "bfloat16": np.dtype("<u2"), "float32": np.dtype("<f4")}
_BLOCK = 1 << 18  # elements per block of the finite check (stays in cache)

if sys.byteorder != "little":  # pragma: no cover - the shard encoder writes native bytes
    raise ImportError("wam4d.store supports little-endian machines only")


def crc32c(data: bytes | memoryview | np.ndarray, value: int = 0) -> int:
    """crc32c of ``data`` (continued from ``value``)."""
    return int(google_crc32c.extend(value, data)) if value else int(google_crc32c.value(data))


def to_storage(array: np.ndarray, dtype: str) -> np.ndarray:
    """Convert features to the on-disk dtype (C-contiguous).

    float16/float32 storage casts. bfloat16 storage takes either uint16 bit
    patterns (kept as they are) or floats, rounded to the nearest bfloat16
    (ties to even); any numpy ``bfloat16`` dtype (ml_dtypes) is taken as bits.
    """
    array = np.asarray(array)
    if dtype == "bfloat16":
        if array.dtype == np.uint16 or array.dtype.name == "bfloat16":
            return np.ascontiguousarray(array).view(np.uint16)
        if array.dtype.kind != "f":
            raise TypeError(f"bfloat16 features must be float or uint16 bit patterns, got {array.dtype}")
        bits = np.ascontiguousarray(array, dtype=np.float32).view(np.uint32)
        rounded = bits + np.uint32(0x7FFF) + ((bits >> np.uint32(16)) & np.uint32(1))
        out = (rounded >> np.uint32(16)).astype(np.uint16)
        nan = (bits & np.uint32(0x7FFFFFFF)) > np.uint32(0x7F800000)  # rounding could wrap a NaN
        out[nan] = 0x7FC0
        return out
    if array.dtype.kind not in "fiu":
        raise TypeError(f"features must be numeric, got {array.dtype}")
    with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported by first_nonfinite
        return np.ascontiguousarray(array, dtype=STORAGE_DTYPE[dtype])


def from_storage(stored: np.ndarray, dtype: str) -> np.ndarray:
    """Stored values -> float32 (bfloat16 bits widened exactly)."""
    if dtype == "bfloat16":
        return (stored.astype(np.uint32) << np.uint32(16)).view(np.float32)
    return stored.astype(np.float32)


def first_nonfinite(stored: np.ndarray, dtype: str) -> tuple[int, int] | None:
    """(count, flat index of the first) Inf/NaN values in stored features, or None."""
    uint, mask = _EXPONENT_MASK[dtype]
    flat = stored.reshape(-1).view(uint)
    tmp = np.empty(min(_BLOCK, flat.size), dtype=uint)
    mask = uint(mask)
    for lo in range(0, flat.size, _BLOCK):
        block = flat[lo:lo + _BLOCK]
        out = tmp[:block.size]
        np.bitwise_and(block, mask, out=out)
        if out.max(initial=0) == mask:
            bad = np.flatnonzero((flat[lo:] & mask) == mask)
            return int(bad.size), lo + int(bad[0])
    return None


def shard_path(array_dir: Path, episode: int, ndim: int) -> Path:
    """File of episode ``episode``'s shard in an array with ``ndim`` dims (default key encoding)."""
    return array_dir.joinpath("c", str(episode), *(["0"] * (ndim - 1)))


def file_signature(st: os.stat_result) -> tuple[int, int, int]:
    """(inode, size, mtime_ns): a rewritten or replaced file gets another signature."""
    return (st.st_ino, st.st_size, st.st_mtime_ns)


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def remove_partials(directory: Path) -> list[Path]:
    """Delete stray ``*.partial`` files (from an interrupted write) in ``directory``."""
    removed = []
    if directory.is_dir():
        for p in directory.iterdir():
            if p.name.endswith(PARTIAL_SUFFIX):
                p.unlink(missing_ok=True)
                removed.append(p)
    return removed


def chunk_checksum(crcs: np.ndarray) -> str:
    """Episode checksum: crc32c over the per-chunk crc32c values (uint32, little endian)."""
    return f"{crc32c(np.ascontiguousarray(crcs, dtype='<u4').tobytes()):08x}"


def data_checksum(data: np.ndarray, chunk_frames: int, fill: float | int) -> str:
    """The checksum :func:`write_shard` records, recomputed from episode data read back."""
    crcs = [crc for crc, _ in _chunks(data, chunk_frames, fill)]
    return chunk_checksum(np.asarray(crcs, dtype=np.uint32))


def _chunks(data: np.ndarray, chunk_frames: int, fill: float | int):
    """Yield (crc32c, pieces) per inner chunk; the last one is padded with ``fill``."""
    frames = data.shape[0]
    flat = data.reshape(frames, -1)
    for lo in range(0, frames, chunk_frames):
        piece = flat[lo:lo + chunk_frames]
        pieces = [memoryview(piece).cast("B")]
        if piece.shape[0] < chunk_frames:
            pad = np.full((chunk_frames - piece.shape[0], flat.shape[1]), fill, dtype=data.dtype)
            pieces.append(memoryview(pad).cast("B"))
        crc = 0
        for p in pieces:
            crc = crc32c(p, crc)
        yield crc, pieces


class NonFiniteError(ValueError):
    """Inf/NaN found while writing job ``job``: ``count`` values, the first at flat index ``first``."""

    def __init__(self, job: int, count: int, first: int):
        super().__init__(f"job {job}: {count} non-finite values, first at flat index {first}")
        self.job, self.count, self.first = job, count, first


@dataclass
class ShardJob:
    """One shard to write: ``data`` [F, ...] in the storage dtype; ``check`` = float kind to validate."""

    path: Path
    data: np.ndarray
    chunk_frames: int
    shard_frames: int
    fill: float | int
    check: str | None = None


class _Worker:
    """Runs tasks in a background thread, in order; the first error is kept and raised by finish().

    File writes and numpy's finite checks release the GIL, crc32c does not:
    the caller computes checksums while this thread checks and writes.
    """

    def __init__(self) -> None:
        self._queue: queue.Queue = queue.Queue(maxsize=64)
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while (task := self._queue.get()) is not None:
            if self.error is None:
                try:
                    task()
                except BaseException as err:  # reported by finish()
                    self.error = err

    def put(self, task: Callable[[], object]) -> None:
        if self.error is not None:
            raise self.error
        self._queue.put(task)

    def finish(self) -> None:
        self._queue.put(None)
        self._thread.join()
        if self.error is not None:
            raise self.error


class _Inline:
    """Same interface, running at once: for small episodes a thread costs more than it saves."""

    def put(self, task: Callable[[], object]) -> None:
        task()

    def finish(self) -> None:
        pass


THREADED_BYTES = 8 * 2**20  # episodes at least this large overlap checksums with checks + writes


def write_shards(jobs: list[ShardJob], *, fsync: bool) -> list[str]:
    """Write shard files (tmp, then renamed into place only when every job is valid).

    Any Inf/NaN raises :class:`NonFiniteError` and leaves no file behind;
    returns each job's checksum (:func:`chunk_checksum`).
    """
    tmps: list[Path] = []
    sums: list[str] = []
    total = sum(job.data.nbytes for job in jobs)
    worker: _Worker | _Inline = _Worker() if total >= THREADED_BYTES else _Inline()
    try:
        for k, job in enumerate(jobs):
            if job.shard_frames % job.chunk_frames:
                raise ValueError(f"shard of {job.shard_frames} frames is not a multiple of "
                                 f"{job.chunk_frames}")
            job.path.parent.mkdir(parents=True, exist_ok=True)
            tmps.append(job.path.with_name(f"{job.path.name}.{uuid.uuid4().hex}{PARTIAL_SUFFIX}"))
            fh = open(tmps[-1], "wb")
            sums.append(_encode(k, job, fh, worker))
            if fsync:
                worker.put(lambda fh=fh: (fh.flush(), os.fsync(fh.fileno())))
            worker.put(fh.close)
        worker.finish()
        for job, tmp in zip(jobs, tmps, strict=True):
            os.replace(tmp, job.path)
    except BaseException:
        try:
            worker.finish()
        except BaseException:  # the first error is the one to report
            pass
        for tmp in tmps:
            tmp.unlink(missing_ok=True)
        raise
    return sums


def _check(k: int, data: np.ndarray, lo: int, hi: int, kind: str) -> None:
    bad = first_nonfinite(data[lo:hi], kind)
    if bad is not None:
        rest = first_nonfinite(data[hi:], kind)
        per_frame = int(np.prod(data.shape[1:], dtype=np.int64))
        raise NonFiniteError(k, bad[0] + (rest[0] if rest else 0), lo * per_frame + bad[1])


def _encode(k: int, job: ShardJob, fh, worker: _Worker | _Inline) -> str:
    data = np.ascontiguousarray(job.data)
    n_chunks = job.shard_frames // job.chunk_frames
    index = np.full((n_chunks, 2), EMPTY, dtype="<u8")
    chunk_bytes = job.chunk_frames * (data[0].nbytes if data.shape[0] else 0)
    crcs = []
    offset = 0
    for c, (crc, pieces) in enumerate(_chunks(data, job.chunk_frames, job.fill)):
        if job.check is not None:
            lo = c * job.chunk_frames
            worker.put(lambda lo=lo: _check(k, data, lo, lo + job.chunk_frames, job.check))
        for p in pieces:
            worker.put(lambda p=p: fh.write(p))
        worker.put(lambda crc=crc: fh.write(_CRC.pack(crc)))
        index[c] = (offset, chunk_bytes + 4)
        offset += chunk_bytes + 4
        crcs.append(crc)
    raw = index.tobytes()
    worker.put(lambda: fh.write(raw + _CRC.pack(crc32c(raw))))
    return chunk_checksum(np.asarray(crcs, dtype=np.uint32))


def write_shard(path: Path, data: np.ndarray, *, chunk_frames: int, shard_frames: int,
                fill: float | int, fsync: bool) -> str:
    """Write one shard file; return its checksum (see :func:`write_shards`)."""
    return write_shards([ShardJob(path, data, chunk_frames, shard_frames, fill)], fsync=fsync)[0]


class ShardMap:
    """Read-only memory map of one shard written by :func:`write_shard`.

    ``frames(rows)`` gathers frames without zarr. ``None`` from :meth:`open`
    means the shard is not in the regular layout (read it through zarr).
    """

    def __init__(self, mm: mmap.mmap, strided: np.ndarray, dtype: np.dtype,
                 frame_shape: tuple[int, ...], chunk_frames: int, signature: tuple[int, ...]):
        self._mm = mm
        self._strided = strided
        self.dtype = dtype
        self.frame_shape = frame_shape
        self.chunk_frames = chunk_frames
        self.signature = signature  # (inode, size, mtime_ns) of the file when it was mapped

    @classmethod
    def open(cls, path: Path, *, dtype: np.dtype, frame_shape: tuple[int, ...], chunk_frames: int,
             shard_frames: int) -> ShardMap | None:
        n_chunks = shard_frames // chunk_frames
        frame_bytes = int(np.prod(frame_shape, dtype=np.int64)) * dtype.itemsize
        chunk_bytes = chunk_frames * frame_bytes + 4
        index_bytes = n_chunks * 16 + 4
        with open(path, "rb") as fh:
            st = os.fstat(fh.fileno())
            size = st.st_size
            if size < index_bytes:
                return None
            mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        index = np.frombuffer(mm, dtype="<u8", count=n_chunks * 2, offset=size - index_bytes)
        index = index.reshape(n_chunks, 2)
        written = int(np.count_nonzero(index[:, 0] != EMPTY))
        regular = np.arange(written, dtype=np.uint64) * np.uint64(chunk_bytes)
        if (not np.array_equal(index[:written, 0], regular)
                or not np.all(index[:written, 1] == chunk_bytes)
                or not np.all(index[written:] == EMPTY)
                or written * chunk_bytes + index_bytes != size):
            del index
            mm.close()
            return None
        base = np.frombuffer(mm, dtype=np.uint8, count=written * chunk_bytes)
        strided = np.lib.stride_tricks.as_strided(
            base, shape=(written, chunk_frames, frame_bytes), strides=(chunk_bytes, frame_bytes, 1),
            writeable=False)
        del index
        return cls(mm, strided, dtype, frame_shape, chunk_frames, file_signature(st))

    def check(self, expected: str | None) -> str | None:
        """None when every chunk matches its stored crc32c and the episode checksum is
        ``expected`` (the done marker's), else what is wrong (reads the whole shard once)."""
        written, chunk_bytes = self._strided.shape[0], self._strided.strides[0]
        view = memoryview(self._mm)
        try:
            crcs = np.empty(written, dtype=np.uint32)
            for c in range(written):
                lo = c * chunk_bytes
                crcs[c] = crc32c(view[lo:lo + chunk_bytes - 4])
                stored = _CRC.unpack_from(view, lo + chunk_bytes - 4)[0]
                if crcs[c] != stored:
                    frames = f"{c * self.chunk_frames}..{(c + 1) * self.chunk_frames - 1}"
                    return (f"chunk {c} (frames {frames}) does not match its stored crc32c "
                            f"({stored:08x} stored, {int(crcs[c]):08x} computed)")
            index = view[written * chunk_bytes:]
            if crc32c(index[:-4]) != _CRC.unpack_from(index, len(index) - 4)[0]:
                return "the shard index does not match its stored crc32c"
        finally:
            view.release()
        if expected is not None and chunk_checksum(crcs) != expected:
            return (f"episode checksum {chunk_checksum(crcs)} != {expected} recorded in the done "
                    "marker (the data changed after it was marked done)")
        return None

    def frames(self, rows: np.ndarray) -> np.ndarray:
        """Copy of the stored frames ``rows`` as [len(rows), *frame_shape] in the storage dtype."""
        rows = np.asarray(rows, dtype=np.int64)
        raw = self._strided[rows // self.chunk_frames, rows % self.chunk_frames]
        return raw.view(self.dtype).reshape(len(rows), *self.frame_shape)

    def close(self) -> None:
        self._strided = None  # type: ignore[assignment]
        try:
            self._mm.close()
        except BufferError:  # a caller still holds a view; the map closes when it is dropped
            pass
