"""Online mode: the teacher in the step reproduces the cached targets exactly (to float16)."""

import json

import numpy as np
import pytest
import torch
from fixtures_train import tiny_train_config

from wam4d.errors import Wam4dError
from wam4d.train.online import OnlineTargets, rebuild_teacher
from wam4d.train.trainer import Trainer


def within_fp16(online: torch.Tensor, cached: torch.Tensor) -> torch.Tensor:
    """Per-element agreement to float16 storage precision (half an ulp, relative 2^-11)."""
    return (online - cached).abs() <= cached.abs() * 2.0**-10 + 1e-6


def test_online_targets_match_cached_on_real_loader_batches(tmp_path, tiny_dataset, tiny_cache):
    cfg = tiny_train_config(tmp_path / "run", tiny_dataset, tiny_cache, num_workers=2, batch_size=3)
    trainer = Trainer(cfg)  # a cached-mode loader: batches carry the cache window
    online = OnlineTargets.from_parts(trainer.parts)
    assert online.teacher.name == "geometric"
    batch = trainer._next_batch()
    z, calls = online.targets(batch)
    cached = batch["teacher"]
    assert z.shape == cached.shape == (3, 3, 64, 56)
    assert 1 <= calls <= 3
    assert within_fp16(z, cached).all()
    # the same windows read one frame off: targets must no longer agree
    eps, ids = batch["episode"].numpy(), batch["frame_ids"].numpy()
    shifted = []
    for e, f in zip(eps, ids, strict=True):
        for delta in (1, -1):  # whichever shift keeps the window inside its clip
            try:
                shifted.append(online.targets_for(np.array([e]), (f + delta)[None])[0][0])
                break
            except Wam4dError:
                continue
    off = torch.stack(shifted)
    assert off.shape == cached.shape
    # the agreement check above fails for every window (static regions may still agree)
    per_window = within_fp16(off, cached).flatten(1).all(dim=1)
    assert not per_window.any(), per_window


def test_online_training_step_runs_the_teacher_and_logs_calls(tmp_path, tiny_dataset, tiny_cache):
    cfg = tiny_train_config(tmp_path / "run", tiny_dataset, tiny_cache, mode="online", steps=1,
                            batch_size=2, log_every=1, val_windows=2, ema=0.0)
    trainer = Trainer(cfg)
    assert "teacher" not in trainer._next_batch()  # nothing read from the cache in online mode
    trainer._iter = None
    last = trainer.fit()
    assert last["teacher_calls"] >= 1 and np.isfinite(last["loss/motion"])
    line = json.loads((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()[-1])
    assert line["teacher_calls"] == last["teacher_calls"]


def test_rebuilt_teacher_must_reproduce_the_recorded_fingerprint():
    ok = rebuild_teacher({"name": "random", "args": {"patch": 16, "dim": 8, "seed": 0}}, False)
    assert ok.config.dim == 8
    with pytest.raises(Wam4dError, match="does not reproduce the cache's fingerprint.*weights"):
        rebuild_teacher({"name": "random", "args": {"patch": 16, "dim": 8, "seed": 0},
                         "weights": "abc"}, False)
    with pytest.raises(Wam4dError, match="records no teacher fingerprint"):
        rebuild_teacher({}, False)
    with pytest.raises(Wam4dError, match="recorded arguments of teacher random do not build.*"
                                         "re-extract"):
        rebuild_teacher({"name": "random", "args": {"patch": 16, "colour": 1}}, False)
