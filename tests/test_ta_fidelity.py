"""Trace Anything fidelity options: pixel range, the official precision recipe, clip policies.

The two official users feed Trace Anything differently (its own inference
script: pixels in [-1, 1], fp32 with bf16 attention, > 40 frames subsampled;
4D-WAM's extraction: pixels in [0, 1], whole segments jointly). Each option
must change what the network sees, be recorded in the cache identity and be
rebuilt exactly by online training. Tiny preset, random init, real datasets.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from fixtures_extract import LEROBOT_CAMERA, write_lerobot_dataset

from wam4d.config import ExtractConfig, StoreConfig
from wam4d.configtools import ConfigError, build
from wam4d.errors import Wam4dError
from wam4d.extract.clips import clip_of_frame, read_clip
from wam4d.extract.job import extract, make_plan
from wam4d.extract.teacher import Clip, clip_policy, clip_times, plan_clips
from wam4d.extract.trace_anything import TraceAnythingTeacher, resolve_precision
from wam4d.extract.trace_anything_layers import time_indices
from wam4d.store.cache import FeatureCache
from wam4d.store.episodes import DatasetSource
from wam4d.store.identity import CacheMismatchError
from wam4d.train.online import OnlineTargets, rebuild_teacher

TINY = {"preset": "tiny", "init": "random", "seed": 3, "height": 32, "width": 48, "device": "cpu"}


def tiny_teacher(**over) -> TraceAnythingTeacher:
    return TraceAnythingTeacher.from_args({**TINY, **over})


def clip_of(frames: np.ndarray, times: np.ndarray | None = None) -> Clip:
    return Clip(episode=0, camera="cam", frame_ids=np.arange(len(frames), dtype=np.int64),
                frames=frames, times=times)


def rel_l2(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    return np.random.default_rng(1).integers(0, 256, size=(6, 40, 56, 3), dtype=np.uint8)


# -- pixel range ---------------------------------------------------------------
def test_pixel_range_zero_one_changes_the_input_features_and_fingerprint(frames):
    minus, zero = tiny_teacher(), tiny_teacher(pixel_range=[0, 1])
    black_white = np.zeros((2, 20, 30, 3), np.uint8)
    black_white[1] = 255
    x = zero.preprocess(black_white)
    assert torch.all(x[0] == 0.0) and torch.all(x[1] == 1.0)
    mid = zero.preprocess(np.full((1, 32, 48, 3), 51, np.uint8))
    torch.testing.assert_close(mid, torch.full_like(mid, 51 / 255))
    # the same frames: [-1, 1] is exactly 2 x - 1 of the [0, 1] input
    a, b = zero.preprocess(frames), minus.preprocess(frames)
    assert a.min() >= 0.0 and b.min() < -0.9 and a.max() <= 1.0
    torch.testing.assert_close(b, a * 2 - 1)
    fa, fb = zero.encode(clip_of(frames))["dec"], minus.encode(clip_of(frames))["dec"]
    assert rel_l2(fa, fb) > 0.3  # same weights, same frames: the features are not the same
    fp_zero, fp_minus = zero.fingerprint(), minus.fingerprint()
    assert fp_zero["input"]["pixels"] == "[0, 1]" and fp_minus["input"]["pixels"] == "[-1, 1]"
    assert fp_zero["args"]["pixel_range"] == [0.0, 1.0] and fp_minus["args"]["pixel_range"] == [-1.0, 1.0]


@pytest.mark.parametrize("value", [[0, 255], [-1, 0], [0.5, 1.0], [1, 0]])
def test_other_pixel_ranges_are_refused_naming_the_option(value):
    with pytest.raises(ConfigError, match=r"extract\.teacher_args\.pixel_range: .* \[-1, 1\].*\[0, 1\]"):
        tiny_teacher(pixel_range=value)
    with pytest.raises(ConfigError, match="pixel_range: expected a list"):
        tiny_teacher(pixel_range="0,1")


# -- precision -----------------------------------------------------------------
def test_auto_precision_is_official_on_cuda_and_fp32_on_cpu():
    assert resolve_precision("auto", torch.device("cuda", 0)) == "official"
    assert resolve_precision("auto", torch.device("cpu")) == "fp32"
    assert resolve_precision("bf16", torch.device("cuda", 0)) == "bf16"
    assert tiny_teacher().precision == "fp32"
    prints = {p: tiny_teacher(precision=p).fingerprint()["precision"] for p in ("fp32", "official", "bf16")}
    assert prints == {"fp32": "fp32", "official": "official", "bf16": "bf16"}


def _record_dtypes(net: torch.nn.Module, monkeypatch) -> dict[str, list]:
    """Spy on every attention call and every linear / norm / conv: autocast state and dtypes."""
    seen: dict[str, list] = {"attention": [], "layers": [], "params": []}
    real = torch.nn.functional.scaled_dot_product_attention

    def spy(q, k, v, **kw):
        out = real(q, k, v, **kw)
        seen["attention"].append((torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu"),
                                  q.dtype, out.dtype))
        return out

    def hook(module, inputs, output):
        seen["layers"].append((type(module).__name__, torch.is_autocast_enabled("cpu"),
                               inputs[0].dtype, output.dtype))
        seen["params"] += [p.dtype for p in module.parameters(recurse=False)]

    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention", spy)
    for module in net.modules():
        if isinstance(module, torch.nn.Linear | torch.nn.LayerNorm | torch.nn.Conv2d):
            module.register_forward_hook(hook)
    return seen


def test_official_precision_runs_only_attention_in_bf16(frames, monkeypatch):
    fp32, official, bf16 = (tiny_teacher(precision=p) for p in ("fp32", "official", "bf16"))
    want = fp32.encode(clip_of(frames))["dec"]
    whole = bf16.encode(clip_of(frames))["dec"]
    seen = _record_dtypes(official.net, monkeypatch)
    got = official.encode(clip_of(frames))["dec"]
    spec = official.spec
    # every block's attention ran under bf16 autocast (the encoder once per frame batch)
    assert len(seen["attention"]) == spec.enc_depth + spec.dec_depth
    assert all(a == (True, torch.bfloat16, torch.float32, torch.bfloat16) for a in seen["attention"])
    # ... and nothing else: linears, norms and the patch conv in fp32, outside autocast
    kinds = {name for name, *_ in seen["layers"]}
    assert kinds == {"Linear", "LayerNorm", "Conv2d"}
    assert all(tuple(rest) == (False, torch.float32, torch.float32) for _, *rest in seen["layers"])
    assert seen["params"] and set(seen["params"]) == {torch.float32}
    assert {p.dtype for p in official.net.parameters()} == {torch.float32}
    # close to fp32, not equal to it, and closer than the whole network in bf16
    assert got.dtype == np.float32 and not np.array_equal(got, want)
    assert rel_l2(got, want) < 5e-3
    assert rel_l2(got, want) < rel_l2(whole, want) / 3


def test_fp32_and_bf16_precisions_leave_attention_as_it_was(frames, monkeypatch):
    fp32 = tiny_teacher()
    seen = _record_dtypes(fp32.net, monkeypatch)
    fp32.encode(clip_of(frames[:2]))
    assert seen["attention"] and all(not a[0] and a[3] == torch.float32 for a in seen["attention"])
    bf16 = tiny_teacher(precision="bf16")
    seen = _record_dtypes(bf16.net, monkeypatch)
    bf16.encode(clip_of(frames[:2]))
    linears = [rest for name, *rest in seen["layers"] if name == "Linear"]
    assert linears and all(r[0] and r[2] == torch.bfloat16 for r in linears)  # the whole network


# -- clip policies -------------------------------------------------------------
def official_rows(positions: list[int], n: int) -> list[int]:
    """floor(t * 999) with t = i / (n - 1) rounded to float32, multiplied in float32 (by hand)."""
    return [int(np.floor(np.float32(i / (n - 1)) * np.float32(999))) for i in positions]


def test_official_subsample_of_a_100_frame_clip_by_hand():
    policy = clip_policy(32, 1, "official_subsample")
    assert policy == {"kind": "official_subsample", "frame_stride": 1, "max_frames": 40}
    clips = plan_clips(policy, 100)
    assert len(clips) == 1
    ids = clips[0]
    # stride 100 // 39 = 2: frames 0, 2, ..., 98 (50 of them: the script does not cut to 40)
    assert ids.tolist() == [2 * j for j in range(50)]
    t = clip_times(policy, 100, ids)
    assert t[0] == 0.0 and t[1] == 2 / 99 and t[-1] == 98 / 99  # time before subsampling
    np.testing.assert_array_equal(t, [2 * j / 99 for j in range(50)])
    rows = time_indices(len(ids), times=t).tolist()
    assert rows[:3] == [0, 20, 40] and rows[-1] == 988  # 2 * 999 / 99 = 20.18, 98 * 999 / 99 = 988.9
    assert rows == official_rows(list(range(0, 100, 2)), 100)
    # 79 frames: stride 2 -> 40 frames; 41..77 frames: stride 1 -> as they are; <= 40: as they are
    assert plan_clips(policy, 79)[0].tolist() == list(range(0, 79, 2))
    np.testing.assert_array_equal(clip_times(policy, 79, plan_clips(policy, 79)[0]),
                                  [i / 78 for i in range(0, 79, 2)])
    for n in (77, 41, 40, 7):
        assert plan_clips(policy, n)[0].tolist() == list(range(n))
        np.testing.assert_array_equal(clip_times(policy, n, np.arange(n)), [i / (n - 1) for i in range(n)])
    # with frame_stride 2 the episode's video is 0, 2, ..., 198 (100 frames): stride 2 of those
    strided = clip_policy(32, 2, "official_subsample")
    ids = plan_clips(strided, 200)[0]
    assert ids.tolist() == [4 * j for j in range(50)]
    np.testing.assert_array_equal(clip_times(strided, 200, ids), [2 * j / 99 for j in range(50)])
    index, got = clip_of_frame(policy, 100, 42)
    assert index == 0 and got.tolist() == clips[0].tolist()
    with pytest.raises(KeyError, match="frame 43 is not in any clip"):
        clip_of_frame(policy, 100, 43)


def test_whole_segment_and_balanced_disjoint_by_hand():
    whole = clip_policy(32, 3, "whole_segment")
    assert whole == {"kind": "whole_segment", "frame_stride": 3}
    (ids,) = plan_clips(whole, 100)
    assert ids.tolist() == list(range(0, 100, 3)) and len(ids) == 34
    np.testing.assert_array_equal(clip_times(whole, 100, ids), [j / 33 for j in range(34)])
    assert len(plan_clips(clip_policy(32, 1, "whole_segment"), 500)[0]) == 500  # no cap
    balanced = clip_policy(40, 1)
    assert balanced == {"kind": "balanced_disjoint", "clip_frames": 40, "frame_stride": 1}
    clips = plan_clips(balanced, 100)
    assert [len(c) for c in clips] == [34, 33, 33]
    np.testing.assert_array_equal(clip_times(balanced, 100, clips[1]), [j / 32 for j in range(33)])
    assert plan_clips(whole, 0) == []


def test_unknown_clip_policies_list_the_known_ones():
    with pytest.raises(ConfigError, match="extract.clip_policy: 'overlap' is not one of "
                                          "'balanced_disjoint', 'official_subsample', 'whole_segment'"):
        build(ExtractConfig, {"clip_policy": "overlap"}, "extract")
    with pytest.raises(Wam4dError, match="unknown clip policy 'overlap'; this wam4d knows "
                                         "balanced_disjoint, official_subsample, whole_segment"):
        plan_clips({"kind": "overlap", "frame_stride": 1}, 10)
    with pytest.raises(Wam4dError, match="unknown clip policy"):
        clip_of_frame({"kind": "sliding"}, 10, 0)


def test_the_teacher_embeds_the_clip_times_it_is_given(frames):
    teacher = tiny_teacher()
    default = teacher.encode(clip_of(frames))["dec"]
    explicit = teacher.encode(clip_of(frames, np.arange(6) / 5))["dec"]
    np.testing.assert_array_equal(default, explicit)
    # frames 0, 2, ..., 10 of an 11-frame video: times 0, 0.2, ..., 1 -> the same rows
    np.testing.assert_array_equal(teacher.encode(clip_of(frames, np.arange(0, 11, 2) / 10))["dec"], default)
    # frames 0, 2, ..., 10 of a 12-frame video: other times, other features
    shifted = teacher.encode(clip_of(frames, np.arange(0, 11, 2) / 11))["dec"]
    assert not np.allclose(shifted, default, atol=1e-3)
    with pytest.raises(Wam4dError, match="clip times"):
        teacher.encode(clip_of(frames, np.linspace(0, 1.5, 6)))


# -- extraction and online training on a real dataset ------------------------------
@pytest.fixture(scope="module")
def long_dataset(tmp_path_factory):
    """Two 80-frame episodes (LeRobotDataset.create, h264): long enough to be subsampled."""
    return write_lerobot_dataset(tmp_path_factory.mktemp("long") / "ds", episodes=2, length=80)


def _config(dataset, out, policy: str, **over) -> ExtractConfig:
    over.setdefault("teacher_args", {**TINY, "seed": 5})
    return ExtractConfig(dataset=str(dataset), output=str(out), teacher="trace_anything",
                         clip_policy=policy, **over)


@pytest.mark.parametrize("policy,stride", [("official_subsample", 1), ("whole_segment", 2)])
def test_extraction_and_online_targets_follow_the_policy(long_dataset, tmp_path, policy, stride):
    out = tmp_path / "cache"
    summary = extract(_config(long_dataset, out, policy, frame_stride=stride),
                      store=StoreConfig(fsync=False, dtype="float32"))
    assert not summary.failed and summary.done == [0, 1]
    cache = FeatureCache.open(out)
    recorded = cache.provenance["preprocessing"]["clip_policy"]
    assert recorded["kind"] == policy and recorded["frame_stride"] == stride
    want_ids = list(range(0, 80, 2))  # both: 40 frames, one clip per episode (80 // 39 = 2)
    n_video = 80 if policy == "official_subsample" else 40
    want_t = [(i // stride) / (n_video - 1) for i in want_ids]  # 2j/79, or j/39
    source = DatasetSource(long_dataset)
    teacher = TraceAnythingTeacher.from_args({**TINY, "seed": 5})
    for ep in (0, 1):
        assert cache.frame_ids(ep).tolist() == want_ids and set(cache.clip_ids(ep).tolist()) == {0}
        cached = cache.read(LEROBOT_CAMERA, "dec", ep, want_ids)
        clip = read_clip(source, ep, LEROBOT_CAMERA, np.asarray(want_ids), geometry=False)
        timed = dataclasses.replace(clip, times=np.asarray(want_t))
        # what the job, online training and the probes read: the recorded policy's times
        np.testing.assert_array_equal(read_clip(source, ep, LEROBOT_CAMERA, np.asarray(want_ids),
                                                geometry=False, policy=recorded).times, want_t)
        np.testing.assert_allclose(cached, teacher.encode(timed)["dec"], atol=1e-5)
        if policy == "official_subsample":  # the times are the subsampling's, not j / 39
            assert not np.allclose(cached, teacher.encode(clip)["dec"], atol=1e-3)
    # online mode rebuilds the teacher and exactly the cached clip (frames and times)
    online = OnlineTargets(rebuild_teacher(cache.provenance["teacher"], False), source, cache,
                           LEROBOT_CAMERA, "dec")
    windows = np.array([[0, 2, 4], [60, 62, 64]])
    z, calls = online.targets_for(np.array([0, 1]), windows)
    assert calls == 2 and tuple(z.shape) == (2, 3, 6, 64)
    for row, ep in enumerate((0, 1)):
        np.testing.assert_allclose(z[row].numpy(), cache.read(LEROBOT_CAMERA, "dec", ep, windows[row]),
                                   atol=1e-5)


def test_each_option_changes_the_cache_identity(long_dataset, tmp_path):
    plans = {p: make_plan(_config(long_dataset, tmp_path / p, p)) for p in
             ("balanced_disjoint", "official_subsample", "whole_segment")}
    policies = [plan.provenance["preprocessing"]["clip_policy"] for plan in plans.values()]
    assert len({str(p) for p in policies}) == 3
    assert [len(c) for c in plans["balanced_disjoint"].clips[0]] == [27, 27, 26]  # clip_frames 32
    assert [len(c) for c in plans["official_subsample"].clips[0]] == [40]
    assert [len(c) for c in plans["whole_segment"].clips[0]] == [80]
    teachers = [make_plan(_config(long_dataset, tmp_path / "x", "whole_segment",
                                  teacher_args={**TINY, **over})).provenance["teacher"]
                for over in ({}, {"pixel_range": [0, 1]}, {"precision": "official"},
                             {"precision": "bf16"})]
    assert len({str(t) for t in teachers}) == 4
    # a cache of one policy refuses to be resumed or read as another
    out = tmp_path / "official"
    store = StoreConfig(fsync=False)
    assert not extract(_config(long_dataset, out, "official_subsample"), store=store).failed
    with pytest.raises(CacheMismatchError, match="clip_policy"):
        FeatureCache.open(out, expect_provenance=plans["whole_segment"].provenance)
    with pytest.raises(CacheMismatchError, match="clip_policy"):
        extract(_config(long_dataset, out, "whole_segment"), store=store, resume=True)
    # a max_frames guard shorter than the policy's clips fails before any work
    guarded = _config(long_dataset, tmp_path / "guarded", "whole_segment",
                      teacher_args={**TINY, "max_frames": 64})
    with pytest.raises(Wam4dError, match=r"episode 0 gives a clip of 80 frames.*max_frames=64"):
        extract(guarded, store=store)
    assert not (tmp_path / "guarded").exists()
