"""Per-episode write locks on a feature cache (an episode's claim): OS record locks, one byte per episode.

A writer holds the claim of an episode while it writes that episode (stray
``.partial`` clean-up, shards, done marker), so two processes never write the
same episode and never delete each other's in-flight files. The claim of
episode ``e`` is an exclusive ``fcntl`` record lock on byte ``e`` of
``<cache>/claims.lock``: the kernel releases it when its process exits, also
on kill -9, so a crashed writer never leaves a stale claim. Record locks work
on local file systems and on NFS (v4, or v3 with lockd).

Record locks belong to a process, not to a file handle, and closing *any*
handle of the file drops all of them; so each process opens the lock file of
a cache once (a module-level table) and keeps it open. Claims are not
inherited across ``fork``.
"""

from __future__ import annotations

import errno
import fcntl
import os
import socket
import struct
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from wam4d.errors import Wam4dError
from wam4d.writer_lock import same_file

LOCK_NAME = "claims.lock"

_LOCK = threading.Lock()
_FILES: dict[str, tuple[int, int, set[int]]] = {}  # real path -> (pid, fd, episodes held)


def _entry(cache: Path) -> tuple[int, set[int]]:
    """(fd, held episodes) of this process for the cache's lock file (opened once, and again
    when the cache was deleted and built anew at the same path: the old file's claims are void)."""
    key = os.path.realpath(cache / LOCK_NAME)
    pid, fd, held = _FILES.get(key, (-1, -1, set()))
    if pid == os.getpid() and not same_file(fd, key):
        os.close(fd)
        pid = -1
    if pid != os.getpid():  # first use, or a forked child (it holds none of its parent's claims)
        fd = os.open(key, os.O_RDWR | os.O_CREAT, 0o644)
        held = set()
        _FILES[key] = (os.getpid(), fd, held)
    return fd, held


def acquire(cache: str | Path, episode: int, *, wait: bool = False) -> bool:
    """Claim ``episode``: True when this process now holds it (or already did), False when
    another process holds it and ``wait`` is False; with ``wait`` block until it is free."""
    with _LOCK:
        fd, held = _entry(Path(cache))
        if episode in held:
            return True
    flags = fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB
    try:
        fcntl.lockf(fd, flags, 1, int(episode), os.SEEK_SET)
    except OSError as err:
        if err.errno in (errno.EACCES, errno.EAGAIN):
            return False
        raise
    with _LOCK:
        held.add(int(episode))
    return True


def release(cache: str | Path, episode: int) -> None:
    """Give up the claim of ``episode`` (no-op when not held)."""
    with _LOCK:
        fd, held = _entry(Path(cache))
        if int(episode) in held:
            fcntl.lockf(fd, fcntl.LOCK_UN, 1, int(episode), os.SEEK_SET)
            held.discard(int(episode))


# struct flock of Linux (64-bit off_t): l_type, l_whence, l_start, l_len, l_pid
_FLOCK = "hhqqi4x"


def holders(cache: str | Path) -> dict[int, int]:
    """Episodes whose claim another process holds now, with its PID (``F_GETLK``; this
    process's own claims never conflict with it, so they are not listed)."""
    with _LOCK:
        fd, _ = _entry(Path(cache))
    out: dict[int, int] = {}
    start = 0
    while True:
        probe = struct.pack(_FLOCK, fcntl.F_WRLCK, os.SEEK_SET, start, 0, 0)
        kind, _, first, length, pid = struct.unpack(_FLOCK, fcntl.fcntl(fd, fcntl.F_GETLK, probe))
        if kind == fcntl.F_UNLCK:
            return out
        if length == 0:  # to the end of the file: every episode from there
            out[first] = pid
            return out
        out.update({e: pid for e in range(first, first + length)})
        start = first + length


@contextmanager
def all_claimed(cache: str | Path) -> Iterator[None]:
    """Hold the claims of every episode for the block (deleting the cache), or refuse naming
    the episodes and processes that hold some."""
    with _LOCK:
        fd, held = _entry(Path(cache))
    try:
        fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB, 0, 0, os.SEEK_SET)
    except OSError as err:
        if err.errno not in (errno.EACCES, errno.EAGAIN):
            raise
        busy = holders(cache)
        listed = ", ".join(f"episode {e} (process {p})" for e, p in sorted(busy.items())[:8])
        raise Wam4dError(f"{cache}: another process is writing this cache: {listed or 'a claim'} "
                         f"on {socket.gethostname()} holds it; let it finish or stop it, then run "
                         "again") from None
    try:
        yield
    finally:
        with _LOCK:
            fcntl.lockf(fd, fcntl.LOCK_UN, 0, 0, os.SEEK_SET)  # this process's claims with it
            held.clear()


def holds(cache: str | Path, episode: int) -> bool:
    with _LOCK:
        return int(episode) in _entry(Path(cache))[1]


@contextmanager
def claimed(cache: str | Path, episode: int, *, wait: bool = False) -> Iterator[bool]:
    """Hold the claim of ``episode`` for the block; yields False (holding nothing) when
    another process has it. A claim this process already held stays held afterwards."""
    had = holds(cache, episode)
    got = acquire(cache, episode, wait=wait)
    try:
        yield got
    finally:
        if got and not had:
            release(cache, episode)


@contextmanager
def required(cache: str | Path, episode: int) -> Iterator[None]:
    """Hold the claim of ``episode`` for the block, or refuse: another process is writing it."""
    with claimed(cache, episode) as got:
        if not got:
            raise Wam4dError(f"{cache}: episode {episode} is being written by another process "
                             "(it holds the episode's claim); let it finish, or stop it and run "
                             "`wam4d extract --resume`")
        yield
