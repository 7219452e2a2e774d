"""Online mode with the Trace Anything teacher (tiny preset) on a dataset written by lerobot.

The dataset is what a new user brings: ``LeRobotDataset.create`` with a
96 x 128 camera ``observation.images.top``, 14-d state, 7-d action, 30 fps.
The teacher runs with random weights, or with a saved random state dict
loaded as its weights file.
"""

import json
import shutil

import numpy as np
import pytest
import torch
from fixtures_extract import write_lerobot_dataset
from fixtures_train import tiny_train_config

from wam4d.cli.commands import main
from wam4d.cli.inputs import with_extract_weights
from wam4d.config import BenchConfig, ExtractConfig, StoreConfig, load_pipeline
from wam4d.errors import Wam4dError
from wam4d.extract.job import extract
from wam4d.extract.trace_anything import TraceAnythingConfig, TraceAnythingTeacher, file_sha256
from wam4d.store.cache import FeatureCache
from wam4d.train.online import OnlineTargets, rebuild_teacher
from wam4d.train.trainer import Trainer

TA_ARGS = {"preset": "tiny", "init": "random", "height": 96, "width": 128}
# the model sees 24 x 32 px in 8 px patches (3 x 4 tokens); the teacher's 6 x 8 grid pools onto it
SMALL = dict(image_size=24, steps=2, batch_size=2, val_windows=2, ema=0.0, log_every=1, val_every=2,
             ckpt_every=2)


@pytest.fixture(scope="module")
def ta_dataset(tmp_path_factory):
    return write_lerobot_dataset(tmp_path_factory.mktemp("ta_data") / "ds")


def extract_argv(dataset, out, args) -> list[str]:
    return ["extract", f"--extract.dataset={dataset}", f"--extract.output={out}",
            "--extract.teacher=trace_anything", f"--extract.teacher_args={json.dumps(args)}",
            "--extract.clip_frames=16", "--store.fsync=false"]


@pytest.fixture(scope="module")
def ta_cache(ta_dataset, tmp_path_factory):
    """The drill's cache: `wam4d extract` with the tiny random Trace Anything teacher."""
    out = tmp_path_factory.mktemp("ta_cache") / "cache"
    assert main(extract_argv(ta_dataset, out, TA_ARGS)) == 0
    return out


def train_argv(dataset, cache, output, mode, *extra) -> list[str]:
    cfg = tiny_train_config(output, dataset, cache, mode=mode, **SMALL)
    keys = ("dataset", "cache", "output", "mode", "preset", "image_size", "patch", "future_frames",
            "frame_stride", "action_chunk", "steps", "batch_size", "num_workers", "val_windows",
            "val_fraction", "ema", "threads", "log_every", "val_every", "ckpt_every")
    return ["train", *(f"--train.{k}={getattr(cfg, k)}" for k in keys), *extra]


@pytest.fixture(scope="module")
def ta_cached_run(ta_dataset, ta_cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("ta_run") / "cached"
    assert main(train_argv(ta_dataset, ta_cache, out, "cached")) == 0
    return out


def within_fp16(online: torch.Tensor, cached: torch.Tensor) -> torch.Tensor:
    """Per-element agreement to float16 storage precision (half an ulp, relative 2^-11)."""
    return (online - cached).abs() <= cached.abs() * 2.0**-10 + 1e-6


def assert_online_equals_cached(cfg) -> OnlineTargets:
    """Online targets of real loader batches equal the cache's windows to float16 precision."""
    trainer = Trainer(cfg)  # cached mode: its batches carry the cache's window
    online = OnlineTargets.from_parts(trainer.parts)
    assert online.teacher.name == "trace_anything"
    for _ in range(2):
        batch = trainer._next_batch()
        z, calls = online.targets(batch)
        cached = batch["teacher"]
        assert z.shape == cached.shape == (2, 3, 48, 64) and calls >= 1
        assert within_fp16(z, cached).all()
        # the agreement is not trivial: the teacher's frames differ from one another
        assert not within_fp16(cached[:, 1:], cached[:, :-1]).all()
    return online


def test_drill_trains_cached_and_online_with_the_recorded_teacher(ta_dataset, ta_cache, ta_cached_run,
                                                                 tmp_path, capsys):
    teacher = FeatureCache.open(ta_cache).provenance["teacher"]
    # the cache records the teacher's full arguments, defaults included, and what checks them
    want = json.loads(json.dumps(TraceAnythingTeacher.from_args(TA_ARGS).fingerprint()["args"]))
    assert teacher["args"] == want and set(want) == set(TraceAnythingConfig.__dataclass_fields__)
    assert teacher["args"]["init"] == "random" and teacher["weights"] == {"init": "random", "seed": 0}
    assert (ta_cached_run / "metrics.jsonl").exists()
    online_run = tmp_path / "online"
    assert main(train_argv(ta_dataset, ta_cache, online_run, "online")) == 0, capsys.readouterr().err
    last = json.loads((online_run / "metrics.jsonl").read_text().splitlines()[-1])
    assert last["teacher_calls"] >= 1 and np.isfinite(last["loss/motion"])
    cfg = tiny_train_config(tmp_path / "cmp", ta_dataset, ta_cache, **SMALL)
    assert_online_equals_cached(cfg)


@pytest.fixture(scope="module")
def weights_cache(ta_dataset, tmp_path_factory):
    """A cache extracted with a saved random state dict as the weights file: (cache, weights)."""
    root = tmp_path_factory.mktemp("ta_weights")
    random = TraceAnythingTeacher.from_args({**TA_ARGS, "seed": 7, "device": "cpu"})
    path = root / "at_extraction" / "trace_anything.pt"
    path.parent.mkdir()
    torch.save(random.net.state_dict(), path)
    args = {"preset": "tiny", "weights": str(path), "height": 96, "width": 128}
    cache = root / "cache"
    summary = extract(ExtractConfig(dataset=str(ta_dataset), output=str(cache), teacher="trace_anything",
                                    teacher_args=args, clip_frames=16), store=StoreConfig(fsync=False))
    assert not summary.failed
    return cache, path


def test_moved_weights_load_from_the_command_line_and_the_extract_section(
        ta_dataset, weights_cache, tmp_path, capsys):
    cache, original = weights_cache
    recorded = FeatureCache.open(cache).provenance["teacher"]
    sha = file_sha256(original)
    assert recorded["args"]["weights"] == str(original) and recorded["weights"]["sha256"] == sha
    moved = tmp_path / "elsewhere" / "ta.pt"
    moved.parent.mkdir()
    shutil.copy(original, moved)
    backup = original.with_suffix(".kept")
    original.rename(backup)  # the file is no longer where the cache says
    try:
        argv = train_argv(ta_dataset, cache, tmp_path / "lost", "online")
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"teacher weights {original}" in err and "do not exist" in err
        assert "--train.teacher_weights=PATH" in err
        run = tmp_path / "moved"
        argv = train_argv(ta_dataset, cache, run, "online", f"--train.teacher_weights={moved}")
        assert main(argv) == 0, capsys.readouterr().err
        assert json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])["teacher_calls"] >= 1
        # the same file given where the teacher is configured: extract.teacher_args.weights
        given = [f"--extract.output={cache}", f"--extract.teacher_args={json.dumps({'weights': str(moved)})}",
                 f"--train.cache={cache}"]
        assert load_pipeline(None, given).train.teacher_weights == ""  # the config wires no section
        section = with_extract_weights(load_pipeline(None, given)).train  # the CLI gives it to train
        assert section.teacher_weights == str(moved)
        other = with_extract_weights(load_pipeline(None, [
            f"--extract.teacher_args={json.dumps({'weights': str(moved)})}",
            f"--train.cache={tmp_path / 'another_cache'}"])).train
        assert other.teacher_weights == ""  # that extract section describes another cache
        cfg = tiny_train_config(tmp_path / "cmp", ta_dataset, cache, teacher_weights=section.teacher_weights,
                                **SMALL)
        online = assert_online_equals_cached(cfg)
        assert online.teacher.config.weights == str(moved) and online.teacher.weights_sha256() == sha
    finally:
        backup.rename(original)


def test_weights_with_another_sha256_are_refused_naming_both(weights_cache, tmp_path):
    cache, original = weights_cache
    recorded = FeatureCache.open(cache).provenance["teacher"]
    assert rebuild_teacher(recorded, False).weights_sha256() == recorded["weights"]["sha256"]
    other = tmp_path / "other.pt"  # a valid state dict of the same network, other values
    torch.save(TraceAnythingTeacher.from_args({**TA_ARGS, "seed": 8}).net.state_dict(), other)
    garbage = tmp_path / "garbage.pt"  # not loadable: refused by its hash, so never read as weights
    garbage.write_bytes(b"not a checkpoint")
    for path in (other, garbage):
        with pytest.raises(Wam4dError, match="have sha256") as err:
            rebuild_teacher(recorded, False, str(path))
        text = str(err.value)
        assert file_sha256(path) in text and recorded["weights"]["sha256"] in text
        assert str(path) in text and "not loaded" in text
    with pytest.raises(Wam4dError, match=r"given as train.teacher_weights\) do not exist"):
        rebuild_teacher(recorded, False, str(tmp_path / "missing.pt"))


def test_caches_without_recorded_arguments_say_how_to_proceed(ta_cache):
    recorded = FeatureCache.open(ta_cache).provenance["teacher"]
    old = {k: v for k, v in recorded.items() if k != "args"}  # what wam4d wrote before
    with pytest.raises(Wam4dError, match="runs/x/cache: the cache records no arguments for its "
                                         "teacher trace_anything.*older wam4d.*wam4d extract "
                                         "--overwrite.*--train.mode=cached"):
        rebuild_teacher(old, False, where="runs/x/cache")
    # the recorded arguments are checked by the rest of the fingerprint
    changed = {**recorded, "args": {**recorded["args"], "seed": 1}}
    with pytest.raises(Wam4dError, match="does not reproduce.*weights.seed"):
        rebuild_teacher(changed, False)


def test_bench_cost_runs_online_with_trace_anything(ta_cached_run, tmp_path):
    from wam4d.bench.cost import bench_cost

    bench = BenchConfig(train_run=str(ta_cached_run), output=str(tmp_path / "bench"), warmup_steps=0,
                        block_steps=1, blocks=1, memory_steps=1, modes=("cached", "online"))
    result = bench_cost(bench)
    assert result["modes"]["online"]["teacher_calls_per_step"] >= 1
    assert result["modes"]["cached"]["teacher_calls_per_step"] == 0
    assert result["teacher"]["name"] == "trace_anything" and result["teacher"]["args"]["preset"] == "tiny"
    assert set(result["ratios"]) == {"online/cached"}
    md = (tmp_path / "bench" / "cost.md").read_text()
    assert "Online teacher: trace_anything (preset tiny, init random, height 96, width 128, fp32)" in md
