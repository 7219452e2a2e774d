"""Feature cache round trips, identity checks, validation and readers."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import zarr
from zarr.codecs import Crc32cCodec

from wam4d.errors import Wam4dError
from wam4d.store.cache import CacheMismatchError, FeatureCache
from wam4d.store.episodes import split_episodes
from wam4d.store.shards import ShardMap, write_shard
from wam4d.store.verify import verify_cache

VIEWS = {"observation.images.corner3": {"trace": 12, "conf": 3},
         "observation.images.gripper": {"trace": 5}}
GRIDS = {"observation.images.corner3": (2, 3), "observation.images.gripper": (1, 4)}
LENGTHS = [7, 13, 1, 10]
PROV = {"teacher": {"name": "random", "config": {"seed": 0, "dim": 12}, "weights": "init-seed-0"},
        "preprocessing": {"size": [64, 64], "normalisation": "[-1,1]",
                          "clip_policy": {"clip_frames": 4, "stride": 4}},
        "dataset": {"root": "/data/x", "num_episodes": 4, "episode_lengths": LENGTHS},
        "schema": 1}


def make_episode(ep: int, n: int, seed: int = 0) -> tuple[dict, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed * 1000 + ep)
    feats = {v: {f: rng.standard_normal((n, GRIDS[v][0] * GRIDS[v][1], d)).astype(np.float32) * 3
                 for f, d in fs.items()} for v, fs in VIEWS.items()}
    return feats, np.arange(n, dtype=np.int64) * 3 + 5, (np.arange(n) // 4).astype(np.int32)


def new_cache(path, dtype="float16", chunk_mib=0.0006, prov=PROV, **kw) -> FeatureCache:
    return FeatureCache.create(path, provenance=prov, views=VIEWS, grids=GRIDS,
                               episode_lengths=LENGTHS, dtype=dtype, chunk_mib=chunk_mib, **kw)


@pytest.mark.parametrize("dtype", ["float16", "float32"])
def test_round_trip_ragged_episodes_and_views(tmp_path, dtype):
    cache = new_cache(tmp_path / "c.zarr", dtype=dtype)
    # small chunks: several inner chunks per shard, last one partial
    assert 1 < cache.spec("observation.images.corner3", "trace").chunk_frames < max(LENGTHS)
    data = {}
    for ep in (3, 0, 1):  # out of order; episode 2 left missing
        data[ep] = make_episode(ep, LENGTHS[ep])
        cache.write_episode(ep, *data[ep])
    assert cache.done_episodes() == [0, 1, 3] and cache.missing_episodes() == [2]
    assert cache.missing_episodes(rank=0, world=2) == [2]
    again = FeatureCache.open(tmp_path / "c.zarr", expect_fingerprint=cache.fingerprint)
    assert again.views == list(VIEWS) and again.grid("observation.images.gripper") == (1, 4)
    assert again.features("observation.images.corner3") == {"trace": 12, "conf": 3}
    for ep, (feats, fids, cids) in data.items():
        np.testing.assert_array_equal(again.frame_ids(ep), fids)
        np.testing.assert_array_equal(again.clip_ids(ep), cids)
        for view, fs in feats.items():
            for name, ref in fs.items():
                want = ref.astype(dtype).astype(np.float32)
                np.testing.assert_array_equal(again.read(view, name, ep, fids), want)
                pick = fids[[-1, 0, len(fids) // 2]]
                got = again.read(view, name, ep, pick)
                assert got.dtype == np.float32
                raw = again.read(view, name, ep, pick, raw=True)
                assert raw.dtype == np.dtype(dtype) and np.array_equal(raw.astype(np.float32), got)
                np.testing.assert_array_equal(got, want[[-1, 0, len(fids) // 2]])
                # zarr itself reads the directly written shards, padding beyond the episode = 0
                raw = again.array(again.spec(view, name).key)[ep]
                np.testing.assert_array_equal(raw[: len(fids)].astype(np.float32), want)
                assert not raw[len(fids):].any()
    for mode in ("auto", "zarr"):
        r = pickle.loads(pickle.dumps(again.reader(mode=mode)))  # as a spawned worker gets it
        assert r.episodes == [0, 1, 3]
        np.testing.assert_array_equal(r.read("observation.images.gripper", "trace", 1, data[1][1][[4, 2]]),
                                      again.read("observation.images.gripper", "trace", 1, data[1][1][[4, 2]]))
    with pytest.raises(KeyError, match=r"dataset frame\(s\) \[6\]"):
        again.read("observation.images.corner3", "trace", 0, [5, 6])
    with pytest.raises(KeyError, match="episode 2 is not in the cache"):
        again.read("observation.images.corner3", "trace", 2, [5])
    with pytest.raises(KeyError, match="no feature 'nope'"):
        again.read("observation.images.corner3", "nope", 0, [5])
    assert verify_cache(again).missing == [2]


def test_shard_bytes_identical_to_zarr_writer(tmp_path):
    root = zarr.open_group(str(tmp_path / "z"), mode="w", zarr_format=3)
    arr = root.create_array("a", shape=(2, 9, 3, 2), dtype="<f2", shards=(1, 12, 3, 2), chunks=(1, 4, 3, 2),
                            compressors=[Crc32cCodec()], fill_value=0)
    x = np.random.default_rng(0).standard_normal((7, 3, 2)).astype(np.float16)
    arr[0, :7] = x
    ours = tmp_path / "z" / "a" / "c" / "1" / "0" / "0" / "0"
    write_shard(ours, x, chunk_frames=4, shard_frames=12, fill=0, fsync=False)
    assert ours.read_bytes() == (tmp_path / "z" / "a" / "c" / "0" / "0" / "0" / "0").read_bytes()
    np.testing.assert_array_equal(arr[1, :7], x)
    m = ShardMap.open(ours, dtype=np.dtype("<f2"), frame_shape=(3, 2), chunk_frames=4, shard_frames=12)
    np.testing.assert_array_equal(m.frames(np.array([6, 0, 4])), x[[6, 0, 4]])


def test_bfloat16_round_trips_bit_exactly(tmp_path):
    cache = new_cache(tmp_path / "c.zarr", dtype="bfloat16")
    rng = np.random.default_rng(5)
    view, name = "observation.images.corner3", "trace"
    n = LENGTHS[0]
    feats, fids, cids = make_episode(0, n)
    # bit patterns of finite bfloat16 values (sign, exponent 0..254, any mantissa)
    bits = rng.integers(0, 2**16, size=(n, 6, 12), dtype=np.uint16)
    bits[(bits & 0x7F80) == 0x7F80] &= 0xBFFF
    feats[view][name] = bits
    cache.write_episode(0, feats, fids, cids)
    got = cache.read(view, name, 0, fids)
    assert got.dtype == np.float32
    np.testing.assert_array_equal((got.view(np.uint32) >> 16).astype(np.uint16), bits)
    assert not (got.view(np.uint32) & 0xFFFF).any()
    # float input is rounded to nearest-even: values exactly representable stay exact
    exact = got[:, :3, :3].copy()
    halfway = np.array([1.0 + 2**-8, 1.0 + 3 * 2**-8], dtype=np.float32)  # ties -> even mantissa
    feats2, _, _ = make_episode(1, LENGTHS[1])
    f2 = feats2[view][name]
    f2[:n, :3, :3] = exact
    f2[0, 0, :2] = halfway
    cache.write_episode(1, feats2, np.arange(LENGTHS[1]), np.zeros(LENGTHS[1], np.int32))
    back = cache.read(view, name, 1, np.arange(LENGTHS[1]))
    np.testing.assert_array_equal(back[1:n, :3, :3], exact[1:])
    np.testing.assert_array_equal(back[0, 0, :2], np.array([1.0, 1.0 + 2**-6], dtype=np.float32))
    assert np.abs(back - f2).max() <= np.abs(f2).max() * 2**-8


def test_stale_fingerprint_refused_naming_the_field(tmp_path):
    path = tmp_path / "c.zarr"
    cache = new_cache(path)
    assert new_cache(path).fingerprint == cache.fingerprint  # same identity: reopened (resume)
    other = {**PROV, "teacher": {**PROV["teacher"], "config": {"seed": 1, "dim": 12}}}
    with pytest.raises(CacheMismatchError) as err:
        new_cache(path, prov=other)
    assert err.value.fields == ["teacher.config.seed"]
    assert "teacher.config.seed: cache has 0, expected 1" in str(err.value)
    assert "wam4d extract --overwrite" in str(err.value)
    with pytest.raises(CacheMismatchError, match=r"layout\.dtype"):
        new_cache(path, dtype="bfloat16")
    with pytest.raises(CacheMismatchError, match=r"preprocessing\.clip_policy\.clip_frames"):
        FeatureCache.open(path, expect_provenance={"preprocessing": {"clip_policy": {"clip_frames": 8}}})
    FeatureCache.open(path, expect_provenance={"teacher": PROV["teacher"]})  # partial match is fine
    with pytest.raises(CacheMismatchError, match="fingerprint"):
        FeatureCache.open(path, expect_fingerprint="0" * 20)
    assert isinstance(CacheMismatchError("p", []), Wam4dError)


def test_bad_values_rejected_naming_the_episode_and_nothing_marked(tmp_path):
    cache = new_cache(tmp_path / "c.zarr")
    feats, fids, cids = make_episode(1, LENGTHS[1])
    feats["observation.images.gripper"]["trace"][4, 2, 1] = np.nan
    with pytest.raises(Wam4dError, match=r"episode 1, view 'observation.images.gripper', feature "
                                         r"'trace': 1 non-finite values, first at frame 4, token 2, dim 1"):
        cache.write_episode(1, feats, fids, cids)
    feats, fids, cids = make_episode(1, LENGTHS[1])
    feats["observation.images.corner3"]["conf"][0, 0, 0] = 1e6  # overflows float16
    with pytest.raises(Wam4dError, match="float16 range"):
        cache.write_episode(1, feats, fids, cids)
    feats, fids, cids = make_episode(1, LENGTHS[1])
    feats["observation.images.corner3"]["trace"] = feats["observation.images.corner3"]["trace"][:-1]
    with pytest.raises(Wam4dError, match=r"episode 1, view 'observation.images.corner3', feature 'trace': shape"):
        cache.write_episode(1, feats, fids, cids)
    feats, fids, cids = make_episode(1, LENGTHS[1])
    with pytest.raises(Wam4dError, match="strictly increasing"):
        cache.write_episode(1, feats, fids[::-1].copy(), cids)
    del feats["observation.images.gripper"]
    with pytest.raises(Wam4dError, match="got views"):
        cache.write_episode(1, feats, fids, cids)
    assert cache.done_episodes() == [] and verify_cache(cache).missing == [0, 1, 2, 3]
    with pytest.raises(Wam4dError, match="not a feature cache"):
        (tmp_path / "other").mkdir()
        (tmp_path / "other" / "x.txt").write_text("x")
        new_cache(tmp_path / "other")
    with pytest.raises(Wam4dError, match="no feature cache here"):
        FeatureCache.open(tmp_path / "nothing")


def test_rewrite_is_idempotent_and_cleans_stray_partials(tmp_path):
    cache = new_cache(tmp_path / "c.zarr")
    ep = make_episode(0, LENGTHS[0])
    cache.write_episode(0, *ep)
    first = cache.marker(0)["checksums"]
    shard = cache.spec("observation.images.corner3", "trace").shard(cache.path, 0)
    stray = shard.with_name(shard.name + ".0123abcd.partial")
    stray.write_bytes(b"half a shard")
    cache.write_episode(0, *ep)
    assert not stray.exists()
    assert cache.marker(0)["checksums"] == first and verify_cache(cache).ok == [0]


def test_split_episodes_reproducible_and_disjoint():
    eps = list(range(40))
    train, val = split_episodes(eps, 0.25, seed=7)
    assert (train, val) == split_episodes(eps[::-1], 0.25, seed=7)
    assert len(val) == 10 and not set(train) & set(val) and sorted(train + val) == eps
    assert split_episodes(eps, 0.25, seed=8)[1] != val
    assert split_episodes([3, 9], 0.1, seed=0)[1] in ([3], [9])
    assert split_episodes(eps, 0.0, seed=0) == (eps, [])


def test_reader_in_forked_dataloader_workers(tmp_path):
    import torch
    cache = new_cache(tmp_path / "c.zarr", chunk_mib=1.0)
    data = {ep: make_episode(ep, n) for ep, n in enumerate(LENGTHS)}
    for ep, d in data.items():
        cache.write_episode(ep, *d)
    reader = cache.reader()
    reader.read("observation.images.corner3", "trace", 0, [5])  # parent opens maps before forking
    windows = [(ep, i) for ep, n in enumerate(LENGTHS) for i in range(n)]

    class Windows(torch.utils.data.Dataset):
        def __len__(self):
            return len(windows)

        def __getitem__(self, k):
            ep, i = windows[k]
            fids = data[ep][1][[i, min(i + 2, LENGTHS[ep] - 1)]]
            return torch.from_numpy(reader.read("observation.images.corner3", "trace", ep, fids))

    loader = torch.utils.data.DataLoader(Windows(), batch_size=4, num_workers=2,
                                         multiprocessing_context="fork")
    got = torch.cat(list(loader)).numpy()
    want = np.concatenate([data[ep][0]["observation.images.corner3"]["trace"]
                           [[i, min(i + 2, LENGTHS[ep] - 1)]] for ep, i in windows])
    np.testing.assert_array_equal(got.reshape(want.shape), want.astype(np.float16).astype(np.float32))


def test_large_episode_threaded_writer_validates_and_round_trips(tmp_path):
    """Episodes over THREADED_BYTES overlap checksums with checks and writes in a thread."""
    from wam4d.store import shards

    view = "observation.images.corner3"
    cache = FeatureCache.create(tmp_path / "c.zarr", provenance=PROV, views={view: {"f": 256}},
                                grids={view: (8, 16)}, episode_lengths=[140, 130], dtype="bfloat16")
    rng = np.random.default_rng(0)
    x = rng.standard_normal((140, 128, 256), dtype=np.float32)
    assert x.size * 2 >= shards.THREADED_BYTES
    x[97, 3, 5] = np.float32(np.uint32(0x7FFFFFFF).view(np.float32))  # NaN whose rounding would wrap
    with pytest.raises(Wam4dError, match="episode 0, view .*: 1 non-finite values, first at frame 97, "
                                         "token 3, dim 5"):
        cache.write_episode(0, {view: {"f": x}}, np.arange(140), np.zeros(140, np.int32))
    assert not any(cache.path.rglob("*.partial")) and not cache.spec(view, "f").shard(cache.path, 0).exists()
    x[97, 3, 5] = 0.5
    cache.write_episode(0, {view: {"f": x}}, np.arange(140), np.zeros(140, np.int32))
    got = cache.read(view, "f", 0, [0, 97, 139])
    bits = (x[[0, 97, 139]].view(np.uint32) + 0x7FFF + ((x[[0, 97, 139]].view(np.uint32) >> 16) & 1)) >> 16
    np.testing.assert_array_equal(got.view(np.uint32) >> 16, bits)
    assert verify_cache(cache).ok == [0]


def test_a_cache_renamed_in_by_a_concurrent_creator_is_opened_not_refused(tmp_path, monkeypatch):
    """Two creators of one cache: the second may find no cache, then a full folder, because the
    first renamed its finished cache into place between the two looks. It opens that cache."""
    from wam4d.store import cache as cache_module

    path = tmp_path / "cache.zarr"
    first = new_cache(path)
    real, calls = cache_module._is_cache, []

    def late(p):  # the second creator's first look happened before the rename
        calls.append(p)
        return False if len(calls) == 1 else real(p)

    monkeypatch.setattr(cache_module, "_is_cache", late)
    second = new_cache(path)
    assert second.fingerprint == first.fingerprint and len(calls) >= 2
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(Wam4dError, match="exists and is not a feature cache"):
        new_cache(tmp_path / "other")
