"""`wam4d cache verify` catches corrupted shards and missing markers; readers never return
bytes that do not match their checksums; `info` describes a cache."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from wam4d.cli.commands import main
from wam4d.store.cache import FeatureCache
from wam4d.store.reader import CorruptCacheError
from wam4d.store.verify import verify_cache

VIEW = "observation.images.corner3"


def build(path) -> FeatureCache:
    cache = FeatureCache.create(path, provenance={"teacher": {"name": "random", "config": {"seed": 0}}},
                                views={VIEW: {"features": 16}}, grids={VIEW: (2, 2)},
                                episode_lengths=[6, 9, 5, 8], chunk_mib=0.0005)
    for ep in range(4):
        n = cache.episode_length(ep)
        rng = np.random.default_rng(ep)
        cache.write_episode(ep, {VIEW: {"features": rng.standard_normal((n, 4, 16), dtype=np.float32)}},
                            np.arange(n), np.zeros(n, np.int32))
    return cache


def test_verify_catches_corrupt_shard_and_missing_marker(tmp_path, capsys):
    cache = build(tmp_path / "c.zarr")
    assert verify_cache(cache).passed
    assert main(["cache", "verify", str(cache.path)]) == 0
    assert "PASSED" in capsys.readouterr().out
    # flip bytes inside the data of episode 1 (the zarr chunk checksum no longer matches)
    shard = cache.spec(VIEW, "features").shard(cache.path, 1)
    raw = bytearray(shard.read_bytes())
    raw[40:44] = bytes(b ^ 0xFF for b in raw[40:44])
    shard.write_bytes(bytes(raw))
    cache.marker_path(2).unlink()  # episode 2: data on disk, marker gone
    report = verify_cache(cache)
    assert report.ok == [0, 3]
    assert list(report.corrupt) == [1] and "features" in report.corrupt[1]
    assert list(report.partial) == [2] and "no done marker" in report.partial[2]
    assert cache.done_episodes() == [0, 1, 3]  # corrupt data is only found by re-reading
    assert main(["cache", "verify", str(cache.path)]) == 1
    out = capsys.readouterr().out
    assert "corrupt (1)" in out and "episode 1" in out and "partial (1)" in out and "FAILED" in out
    assert main(["cache", "verify", str(cache.path), "--drop-corrupt"]) == 1
    assert FeatureCache.open(cache.path).missing_episodes() == [1, 2]


def test_verify_catches_data_replaced_after_marker(tmp_path):
    cache = build(tmp_path / "c.zarr")
    # a valid zarr write (chunk checksums fine) that does not match the recorded checksum
    directory = cache.spec(VIEW, "features").directory(cache.path)
    writable = zarr.open_array(str(directory), mode="r+")
    writable[0, 2] = np.ones((4, 16), np.float16)
    report = verify_cache(cache)
    assert list(report.corrupt) == [0] and "checksum mismatch" in report.corrupt[0]


def test_verify_calls_a_deleted_shard_missing(tmp_path):
    cache = build(tmp_path / "c.zarr")
    shard = cache.spec(VIEW, "features").shard(cache.path, 3)
    shard.unlink()  # the episode's marker stays: only re-reading can tell
    report = verify_cache(cache)
    assert report.ok == [0, 1, 2] and list(report.corrupt) == [3]
    assert "shard file" in report.corrupt[3] and "missing" in report.corrupt[3]
    assert str(shard.relative_to(cache.path)) in report.corrupt[3]
    assert "checksum" not in report.corrupt[3]


def flip(path, lo: int, n: int) -> None:
    """Invert ``n`` bytes of a file from offset ``lo`` (rewritten in place)."""
    raw = bytearray(path.read_bytes())
    raw[lo:lo + n] = bytes(b ^ 0xFF for b in raw[lo:lo + n])
    path.write_bytes(bytes(raw))


@pytest.mark.parametrize("mode", ["auto", "zarr"])
def test_readers_refuse_bytes_that_do_not_match_their_checksums(tmp_path, mode):
    cache = build(tmp_path / "c.zarr")
    assert cache.verify_shards([0, 1, 2, 3]) == []
    good = cache.reader(mode=mode).read(VIEW, "features", 1, [0, 1])
    shard = cache.spec(VIEW, "features").shard(cache.path, 1)
    flip(shard, 40, 8)
    # a shard verified earlier is checked again once its file changed
    for reader in (cache.reader(mode=mode), FeatureCache.open(cache.path).reader(mode=mode)):
        with pytest.raises(CorruptCacheError) as err:
            reader.read(VIEW, "features", 1, [0, 1])
        msg = str(err.value)
        assert "episode 1" in msg and str(shard) in msg and "nothing was read" in msg
        assert "wam4d cache verify" in msg and "--drop-corrupt" in msg and "wam4d extract --resume" in msg
        np.testing.assert_array_equal(reader.read(VIEW, "features", 0, [0]),
                                      cache.read(VIEW, "features", 0, [0]))  # the others still read
    flip(shard, 40, 8)  # restored: the same bytes as before read again
    np.testing.assert_array_equal(cache.reader(mode=mode).read(VIEW, "features", 1, [0, 1]), good)


def test_verify_shards_lists_every_damaged_episode_and_data_replaced_after_marker(tmp_path):
    cache = build(tmp_path / "c.zarr")
    flip(cache.spec(VIEW, "features").shard(cache.path, 3), 8, 100)
    writable = zarr.open_array(str(cache.spec(VIEW, "features").directory(cache.path)), mode="r+")
    writable[0, 2] = np.ones((4, 16), np.float16)  # valid chunk checksums, not the marker's
    problems = FeatureCache.open(cache.path).verify_shards([0, 1, 2, 3])
    assert [p[0] for p in problems] == [0, 3]
    assert "recorded in the done marker" in problems[0][3] and "crc32c" in problems[1][3]
    err = CorruptCacheError(cache.path, problems)
    assert "episode(s) 0, 3" in str(err) and str(problems[1][2]) in str(err)


def test_info_describes_the_cache(tmp_path, capsys):
    cache = build(tmp_path / "c.zarr")
    cache.drop_marker(3)
    assert main(["cache", "info", str(cache.path)]) == 0
    out = capsys.readouterr().out
    assert cache.fingerprint in out
    assert "3 done / 4 (1 missing)" in out and "grid 2x2 = 4 tokens" in out
    assert "features: dim 16" in out and "float16" in out and '"seed": 0' in out
    assert main(["cache", "info", str(tmp_path / "none")]) == 2
    assert "no feature cache here" in capsys.readouterr().err


def test_a_verified_shard_is_not_read_again_while_its_file_keeps_its_signature(tmp_path):
    """What store/README.md says is checked when: a change that keeps (inode, size, mtime)
    is served by readers of the cache object that verified the shard, and caught by a new one."""
    import os

    cache = build(tmp_path / "c.zarr")
    assert cache.verify_shards([0, 1, 2, 3]) == []
    good = cache.reader().read(VIEW, "features", 1, [0])
    shard = cache.spec(VIEW, "features").shard(cache.path, 1)
    st = shard.stat()
    with open(shard, "r+b") as fh:  # flip bytes of frame 0 in place (same inode and size)
        raw = bytearray(fh.read(8))
        fh.seek(0)
        fh.write(bytes(b ^ 0xFF for b in raw))
    os.utime(shard, ns=(st.st_atime_ns, st.st_mtime_ns))
    served = cache.reader().read(VIEW, "features", 1, [0])
    assert not np.array_equal(served, good)  # not re-checked: the signature is unchanged
    with pytest.raises(CorruptCacheError, match="episode 1"):
        FeatureCache.open(cache.path).reader().read(VIEW, "features", 1, [0])
    with pytest.raises(CorruptCacheError, match="episode 1"):
        FeatureCache.open(cache.path).reader(mode="zarr").read(VIEW, "features", 1, [0])
