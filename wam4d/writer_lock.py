"""One writer per output folder: an OS lock on ``<folder>/.wam4d-writer.lock``.

Two processes writing one training run, evaluation, run root or compare work
folder would share file names (``step_N.pt.partial``) and overwrite each
other's records (``run_state.json``). Every command that writes such a folder
holds its writer lock for as long as it writes; a second one is refused with
the holder's PID, host, start time and command, which the holder wrote into the
lock file. The lock is ``flock`` on that file: the kernel drops it when the
holding process exits (kill -9 included), so a crash never leaves a stale lock;
the file itself stays and is no content of the folder (``has_content``).

Within one process the lock is re-entrant (one holder per folder), and a folder
deleted and made anew (``--overwrite``) is locked again on its new file.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

from wam4d.errors import Wam4dError

LOCK_NAME = ".wam4d-writer.lock"

_GUARD = threading.Lock()
_HELD: dict[str, tuple[int, int]] = {}  # real folder path -> (pid, fd)


def same_file(fd: int, path: str | Path) -> bool:
    """Whether descriptor ``fd`` is open on the file now at ``path`` (not one deleted since)."""
    try:
        a, b = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def holder(folder: str | Path) -> dict[str, Any] | None:
    """What the lock file of ``folder`` says about its last holder (None if unreadable)."""
    try:
        doc = json.loads((Path(folder) / LOCK_NAME).read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def hold(folder: str | Path, what: str) -> None:
    """Take the writer lock of ``folder`` (made if missing) for this process, or refuse naming
    the process that holds it. ``what`` names the writer in the message (``train.output``)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    key = os.path.realpath(folder)
    path = folder / LOCK_NAME
    with _GUARD:
        pid, fd = _HELD.get(key, (-1, -1))
        if pid == os.getpid() and same_file(fd, path):
            return
        if pid == os.getpid():  # the folder was deleted and made anew: its old lock is void
            os.close(fd)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            _HELD.pop(key, None)
            doc = holder(folder) or {}
            raise Wam4dError(
                f"{what} {folder}: another wam4d process is writing there: process "
                f"{doc.get('pid', '?')} on {doc.get('host', '?')}, since {doc.get('since', '?')} "
                f"({doc.get('command', '?')}); wait for it to finish or stop it, or choose another "
                "output path") from None
        doc = {"pid": os.getpid(), "host": socket.gethostname(),
               "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
               "command": " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(doc).encode(), 0)
        _HELD[key] = (os.getpid(), fd)


def release(folder: str | Path) -> None:
    """Give up the writer lock of ``folder`` (no-op when this process does not hold it)."""
    key = os.path.realpath(folder)
    with _GUARD:
        pid, fd = _HELD.pop(key, (-1, -1))
        if pid == os.getpid():
            os.close(fd)  # closing the only descriptor drops the flock
