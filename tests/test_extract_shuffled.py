"""The ``shuffled`` null teacher: same values as its source cache, no correspondence to the demo."""

from pathlib import Path

import numpy as np
import pytest
from fixtures_extract import tiny_extract_config

from wam4d.cli.commands import main
from wam4d.config import StoreConfig
from wam4d.errors import Wam4dError
from wam4d.extract.clips import build_clip
from wam4d.extract.job import build_teacher, extract
from wam4d.extract.shuffled import derangement, relative_rows
from wam4d.store.cache import FeatureCache
from wam4d.store.verify import verify_cache

VIEW = "observation.images.corner3"
FEATURE = "trajectory"


def _shuffle(dataset: Path, source: Path, out: Path, **args) -> FeatureCache:
    summary = extract(tiny_extract_config(dataset, out, teacher="shuffled",
                                          teacher_args={"source": str(source), **args}),
                      store=StoreConfig(fsync=False))
    assert not summary.failed, summary.failed
    return FeatureCache.open(out)


def _episode(cache: FeatureCache, ep: int) -> np.ndarray:
    return cache.read(VIEW, FEATURE, ep, cache.frame_ids(ep))


@pytest.fixture(scope="module")
def episode_shuffled(tiny_dataset, tiny_oracle_cache, tmp_path_factory):
    return _shuffle(tiny_dataset, tiny_oracle_cache, tmp_path_factory.mktemp("shuf") / "episode",
                    mode="episode", seed=0)


def test_derangement_and_relative_time_rules():
    rng = np.random.default_rng(0)
    for n in (2, 3, 64):
        perm = derangement(n, rng)
        assert sorted(perm.tolist()) == list(range(n)) and not np.any(perm == np.arange(n))
    with pytest.raises(ValueError, match="at least 2"):
        derangement(1, rng)
    assert relative_rows(5, 9).tolist() == [0, 2, 4, 6, 8]
    assert relative_rows(3, 2).tolist() == [0, 1, 1]  # 0.5 rounds up
    assert relative_rows(1, 7).tolist() == [0]


def test_episode_mode_keeps_marginals_and_breaks_the_correspondence(episode_shuffled, tiny_oracle_cache,
                                                                    tiny_dataset):
    src, out = FeatureCache.open(tiny_oracle_cache), episode_shuffled
    assert verify_cache(out).passed
    assert out.grid(VIEW) == src.grid(VIEW) and out.features(VIEW) == src.features(VIEW)
    teacher = build_teacher("shuffled", {"source": str(tiny_oracle_cache)}, has_geometry=True)
    partners = [teacher.partner(e) for e in range(src.num_episodes)]
    assert sorted(partners) == list(range(src.num_episodes))
    assert all(p != e for e, p in enumerate(partners))
    for ep in range(src.num_episodes):
        np.testing.assert_array_equal(out.frame_ids(ep), src.frame_ids(ep))
        np.testing.assert_array_equal(out.clip_ids(ep), src.clip_ids(ep))
        mine, own, theirs = _episode(out, ep), _episode(src, ep), _episode(src, partners[ep])
        rows = relative_rows(len(mine), len(theirs))
        np.testing.assert_array_equal(mine, theirs[rows])  # the partner's frames at equal relative time
        # per frame, the same multiset of values as one source frame
        np.testing.assert_array_equal(np.sort(mine.reshape(len(mine), -1), axis=1),
                                      np.sort(theirs[rows].reshape(len(mine), -1), axis=1))
        assert not np.array_equal(mine, own[relative_rows(len(mine), len(own))])
        assert np.abs(mine - own).mean() > 0.01  # nothing of the episode's own features is kept
    fp = out.provenance["teacher"]
    assert fp["name"] == "shuffled" and fp["args"]["mode"] == "episode" and fp["args"]["seed"] == 0
    assert fp["source"]["fingerprint"] == src.fingerprint and fp["source"]["teacher"]["name"] == "oracle"


def test_token_mode_permutes_positions_with_one_permutation_per_episode(tiny_dataset, tiny_oracle_cache,
                                                                        tmp_path):
    src = FeatureCache.open(tiny_oracle_cache)
    out = _shuffle(tiny_dataset, tiny_oracle_cache, tmp_path / "tokens", mode="tokens", seed=3)
    teacher = build_teacher("shuffled", {"source": str(tiny_oracle_cache), "mode": "tokens", "seed": 3},
                            has_geometry=True)
    n_tok = 64
    perms = []
    for ep in range(src.num_episodes):
        assert teacher.partner(ep) == ep
        perm = teacher.token_permutation(ep, n_tok)
        assert sorted(perm.tolist()) == list(range(n_tok)) and not np.any(perm == np.arange(n_tok))
        mine, own = _episode(out, ep), _episode(src, ep)
        np.testing.assert_array_equal(mine, own[:, perm])  # token i = the source's token perm[i]
        np.testing.assert_array_equal(np.sort(mine.reshape(len(mine), -1), axis=1),
                                      np.sort(own.reshape(len(own), -1), axis=1))
        # temporal statistics per token survive: the same count of exactly static (token, frame pair)s
        assert (np.abs(np.diff(mine, axis=0)).max(-1) == 0).sum() == (np.abs(np.diff(own, axis=0)).max(-1) == 0).sum()
        assert not np.array_equal(mine, own)
        perms.append(perm)
    assert not all(np.array_equal(perms[0], p) for p in perms[1:])  # drawn per episode
    other = build_teacher("shuffled", {"source": str(tiny_oracle_cache), "mode": "tokens", "seed": 4},
                          has_geometry=True)
    assert not np.array_equal(other.token_permutation(0, n_tok), perms[0])
    assert out.provenance["teacher"]["args"]["seed"] == 3


def test_shuffled_is_reproducible_and_serves_online_clips(episode_shuffled, tiny_oracle_cache, tiny_dataset,
                                                         tmp_path):
    again = _shuffle(tiny_dataset, tiny_oracle_cache, tmp_path / "again", mode="episode", seed=0)
    assert again.fingerprint == episode_shuffled.fingerprint
    for ep in range(again.num_episodes):
        np.testing.assert_array_equal(_episode(again, ep), _episode(episode_shuffled, ep))
    # online mode encodes single clips: the same values as the cache
    teacher = build_teacher("shuffled", {"source": str(tiny_oracle_cache)}, has_geometry=True)
    ids = episode_shuffled.frame_ids(2)[episode_shuffled.clip_ids(2) == 1]
    clip = build_clip(tiny_dataset, 2, VIEW, ids, geometry=False)
    np.testing.assert_array_equal(teacher.encode(clip)[FEATURE], episode_shuffled.read(VIEW, FEATURE, 2, ids))


def test_shuffled_refuses_what_cannot_line_up(tiny_dataset, tiny_oracle_cache, tmp_path):
    with pytest.raises(Wam4dError, match="teacher_args.source"):
        build_teacher("shuffled", {}, has_geometry=True)
    with pytest.raises(Wam4dError, match="wam4d compare"):
        build_teacher("shuffled", {"source_teacher": "oracle"}, has_geometry=True)
    cfg = tiny_extract_config(tiny_dataset, tmp_path / "bad", teacher="shuffled", clip_frames=8,
                              teacher_args={"source": str(tiny_oracle_cache)})
    with pytest.raises(Wam4dError, match="clip policy"):
        extract(cfg)
    cfg = tiny_extract_config(tiny_dataset, tmp_path / "bad2", teacher="shuffled",
                              teacher_args={"source": str(tmp_path / "nowhere")})
    with pytest.raises(Wam4dError, match="nowhere"):
        extract(cfg)


def test_shuffled_through_the_cli(tiny_dataset, tiny_oracle_cache, tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["extract", f"--extract.dataset={tiny_dataset}", f"--extract.output={out}",
               "--extract.clip_frames=16", "--store.fsync=false", "--extract.teacher=shuffled",
               f"--extract.teacher_args={{source: {tiny_oracle_cache}, mode: episode, seed: 0}}"])
    assert rc == 0 and "4 episodes written" in capsys.readouterr().out
    assert FeatureCache.open(out).provenance["teacher"]["name"] == "shuffled"
