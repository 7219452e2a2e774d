"""Crash safety and multi-writer ownership of the feature cache, with real writer processes.

This file doubles as the writer program (``python tests/test_store_crash.py write ...``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from wam4d.errors import Wam4dError
from wam4d.store import episode_locks
from wam4d.store.cache import FeatureCache
from wam4d.store.verify import stray_partials, verify_cache

VIEW = "observation.images.corner3"
VIEWS = {VIEW: {"features": 64, "conf": 4}}
GRIDS = {VIEW: (8, 16)}
LENGTHS = [24, 40, 31, 17, 40, 28, 36, 22, 40, 33, 19, 27, 38, 25]
PROVENANCE = {"teacher": {"name": "random", "config": {"seed": 3}}, "schema": 1,
              "preprocessing": {"clip_policy": {"clip_frames": 8, "stride": 8}}}


def episode(ep: int) -> tuple[dict, np.ndarray, np.ndarray]:
    """Deterministic features of episode ``ep`` (what a teacher would return)."""
    n = LENGTHS[ep]
    rng = np.random.default_rng(1000 + ep)
    feats = {VIEW: {name: rng.standard_normal((n, 128, dim), dtype=np.float32)
                    for name, dim in VIEWS[VIEW].items()}}
    return feats, np.arange(n, dtype=np.int64) * 2, (np.arange(n) // 8).astype(np.int32)


def open_cache(path: Path) -> FeatureCache:
    return FeatureCache.create(path, provenance=PROVENANCE, views=VIEWS, grids=GRIDS,
                               episode_lengths=LENGTHS, chunk_mib=0.05)


def run_writer(path: Path, log: Path, rank: int = 0, world: int = 1, stall_before_marker: int = -1) -> None:
    """Write every episode this rank owns that is not done yet; log skips and completions."""
    cache = open_cache(path)
    if stall_before_marker >= 0:
        original = cache._write_marker

        def stalled(ep: int, marker: dict) -> None:
            if ep == stall_before_marker:
                _log(log, f"stalled {ep}")
                time.sleep(600)
            original(ep, marker)

        cache._write_marker = stalled  # type: ignore[method-assign]
    for ep in range(cache.num_episodes):
        if ep % world != rank:
            continue
        if cache.is_done(ep):
            _log(log, f"skip {ep}")
            continue
        cache.write_episode(ep, *episode(ep))
        _log(log, f"done {ep}")


def _log(log: Path, line: str) -> None:
    fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
    try:
        os.write(fd, (line + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)


def _spawn(path: Path, log: Path, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONHASHSEED="0")
    return subprocess.Popen([sys.executable, __file__, "write", str(path), str(log), *extra], env=env)


def _events(log: Path) -> list[tuple[str, int]]:
    if not log.exists():
        return []
    return [(w, int(e)) for w, e in (line.split() for line in log.read_text().splitlines())]


def _wait_for(log: Path, predicate, timeout: float = 60.0) -> None:
    start = time.monotonic()
    while not predicate(_events(log)):
        if time.monotonic() - start > timeout:
            raise AssertionError(f"writer made no progress in {timeout} s: {_events(log)}")
        time.sleep(0.005)


def _checksums(cache: FeatureCache) -> dict[int, dict]:
    return {ep: m["checksums"] for ep, m in cache.done_markers().items()}


def _reference(tmp_path_factory) -> dict[int, dict]:
    ref = open_cache(tmp_path_factory.mktemp("reference") / "cache.zarr")
    for ep in range(ref.num_episodes):
        ref.write_episode(ep, *episode(ep))
    return _checksums(ref)


def test_sigkill_mid_run_then_resume_matches_uninterrupted(tmp_path, tmp_path_factory):
    reference = _reference(tmp_path_factory)
    path, log = tmp_path / "cache.zarr", tmp_path / "log.txt"
    rng = np.random.default_rng(0)
    for _ in range(3):  # kill three times at random points after some progress
        before = sum(w == "done" for w, _ in _events(log))
        proc = _spawn(path, log)
        _wait_for(log, lambda ev, b=before: sum(w == "done" for w, _ in ev) >= b + 1)
        time.sleep(float(rng.uniform(0.0, 0.03)))
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
        cache = FeatureCache.open(path)
        assert not verify_cache(cache).corrupt  # a kill never leaves an episode marked done with bad data
    proc = _spawn(path, log)
    assert proc.wait(timeout=120) == 0
    cache = FeatureCache.open(path)
    assert cache.done_episodes() == list(range(len(LENGTHS)))
    assert _checksums(cache) == reference
    done = [e for w, e in _events(log) if w == "done"]
    skipped = {e for w, e in _events(log) if w == "skip"}
    assert len(done) == len(set(done)), f"an episode was completed twice: {done}"
    assert set(done) | skipped == set(range(len(LENGTHS)))
    assert verify_cache(cache).passed
    assert stray_partials(cache) == []
    for ep in (0, 5, 13):
        feats, fids, _ = episode(ep)
        got = cache.read(VIEW, "features", ep, fids)
        np.testing.assert_array_equal(got, feats[VIEW]["features"].astype(np.float16).astype(np.float32))


def test_kill_between_data_and_marker_is_not_done(tmp_path):
    path, log = tmp_path / "cache.zarr", tmp_path / "log.txt"
    proc = _spawn(path, log, "--stall-before-marker", "2")
    _wait_for(log, lambda ev: ("stalled", 2) in ev)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    cache = FeatureCache.open(path)
    assert cache.done_episodes() == [0, 1]
    report = verify_cache(cache)
    assert 2 in report.partial and "no done marker" in report.partial[2]
    assert not report.corrupt
    run_writer(path, log)
    assert verify_cache(cache).passed
    assert [e for w, e in _events(log) if w == "skip"] == [0, 1]


def test_two_concurrent_writers_produce_the_union(tmp_path, tmp_path_factory):
    reference = _reference(tmp_path_factory)
    path = tmp_path / "cache.zarr"
    logs = [tmp_path / f"rank{r}.txt" for r in range(2)]
    procs = [_spawn(path, logs[r], "--rank", str(r), "--world", "2") for r in range(2)]
    assert [p.wait(timeout=120) for p in procs] == [0, 0]
    cache = FeatureCache.open(path)
    assert cache.done_episodes() == list(range(len(LENGTHS)))
    assert _checksums(cache) == reference
    for r in range(2):
        mine = [e for w, e in _events(logs[r]) if w == "done"]
        assert mine == [e for e in range(len(LENGTHS)) if e % 2 == r]
    assert verify_cache(cache).passed


def test_an_episode_in_flight_is_refused_to_a_second_writer(tmp_path, tmp_path_factory):
    """The writer of episode 0 holds its claim until the marker is written; a kill frees it."""
    reference = _reference(tmp_path_factory)
    path, log = tmp_path / "cache.zarr", tmp_path / "log.txt"
    proc = _spawn(path, log, "--stall-before-marker", "0")
    try:
        _wait_for(log, lambda ev: ("stalled", 0) in ev)
        cache = open_cache(path)
        shard = cache.spec(VIEW, "features").shard(path, 0)
        before = shard.stat()
        assert not episode_locks.acquire(path, 0)
        with pytest.raises(Wam4dError, match="episode 0 is being written by another process"):
            cache.write_episode(0, *episode(0))
        after = shard.stat()  # the first writer's file was neither replaced nor deleted
        assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)
        cache.write_episode(1, *episode(1))  # other episodes are free
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert episode_locks.acquire(path, 0, wait=True)  # the kernel dropped the dead writer's claim
    episode_locks.release(path, 0)
    cache.write_episode(0, *episode(0))
    assert _checksums(cache) == {e: reference[e] for e in (0, 1)}


if __name__ == "__main__" and len(sys.argv) > 1 and sys.argv[1] == "write":
    import argparse

    ap = argparse.ArgumentParser(allow_abbrev=False)
    ap.add_argument("cmd")
    ap.add_argument("path", type=Path)
    ap.add_argument("log", type=Path)
    ap.add_argument("--rank", type=int, default=0)
    ap.add_argument("--world", type=int, default=1)
    ap.add_argument("--stall-before-marker", type=int, default=-1)
    a = ap.parse_args()
    run_writer(a.path, a.log, a.rank, a.world, a.stall_before_marker)
    print(json.dumps({"written": True}))
