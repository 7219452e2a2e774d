"""Random-shift augmentation: frames and cached teacher tokens move together, reproducibly."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from fixtures_train import tiny_train_config

from wam4d.models import checkpoint as ck
from wam4d.train.augment import random_shift, shift_frames, shift_tokens
from wam4d.train.trainer import Trainer


def test_a_window_moves_as_one_and_each_window_by_its_own_offset():
    frames = torch.zeros(2, 3, 3, 16, 16, dtype=torch.uint8)
    frames[:, :, :, 6:8, 4:6] = 255  # a bright square in every frame of both windows
    moved = shift_frames(frames, torch.tensor([[3, -2], [0, 1]]))
    ys, xs = torch.nonzero(moved[0, 0, 0], as_tuple=True)
    assert (ys.min(), xs.min()) == (4, 7)  # moved by x +3, y -2
    ys, xs = torch.nonzero(moved[1, 2, 0], as_tuple=True)
    assert (ys.min(), xs.min()) == (7, 4)
    assert all(torch.equal(moved[0, f], moved[0, 0]) for f in range(3))  # current and future alike
    assert moved.dtype == torch.uint8
    edge = torch.arange(16, dtype=torch.float32).expand(1, 1, 1, 16, 16)
    assert torch.equal(shift_frames(edge, torch.tensor([[2, 0]]))[0, 0, 0, 0, :3], torch.zeros(3))  # replicated


def test_teacher_tokens_follow_the_frames_they_describe():
    gen = torch.Generator().manual_seed(0)
    frames = F.interpolate(torch.rand(3, 2, 8, 8, generator=gen), size=(32, 32), mode="bilinear")
    frames = frames.reshape(3, 2, 1, 32, 32)
    offsets = torch.tensor([[8, 0], [-8, 8], [0, -8]])  # whole teacher cells of this 4x4 grid

    def tokens(x):  # a teacher that describes each 8x8 region by its mean
        pooled = F.avg_pool2d(x.reshape(-1, 1, 32, 32), 8).reshape(3, 2, 1, 16)
        return pooled.permute(0, 1, 3, 2)  # [B, F, 16, 1]

    shifted = shift_tokens(tokens(frames), offsets, (4, 4), (32, 32))
    direct = tokens(shift_frames(frames, offsets))
    inner = torch.zeros(4, 4, dtype=torch.bool)
    inner[1:3, 1:3] = True  # away from the replicated edges
    assert torch.allclose(shifted[:, :, inner.reshape(-1)], direct[:, :, inner.reshape(-1)], atol=1e-5)
    assert not torch.allclose(shifted, tokens(frames))


def test_no_shift_leaves_the_batch_alone_and_latents_are_refused():
    batch = {"frames": torch.rand(2, 3, 3, 8, 8)}
    assert random_shift(batch, 0, torch.Generator()) is batch
    with pytest.raises(ValueError, match="augment_shift"):
        random_shift({**batch, "latents": torch.zeros(2)}, 2, torch.Generator())


def test_shifted_training_is_reproducible_resumable_and_differs(tmp_path, tiny_dataset, train_cache):
    kw = dict(steps=4, log_every=1, ckpt_every=2, val_every=2, augment_shift=3)
    runs = {}
    for name, extra in (("a", {}), ("b", {}), ("plain", {"augment_shift": 0})):
        Trainer(tiny_train_config(tmp_path / name, tiny_dataset, train_cache, **{**kw, **extra})).fit()
        runs[name] = ck.load_checkpoint(tmp_path / name)["model"]
    split = tiny_train_config(tmp_path / "split", tiny_dataset, train_cache, **kw)
    Trainer(split).fit(until=2)
    Trainer(split, resume=True).fit()
    runs["split"] = ck.load_checkpoint(tmp_path / "split")["model"]
    same = [all(torch.equal(runs["a"][k], runs[o][k]) for k in runs["a"]) for o in ("b", "split", "plain")]
    assert same == [True, True, False]


def test_state_dropout_blanks_whole_windows_and_a_stateless_policy_ignores_its_state(tmp_path, tiny_dataset):
    import numpy as np

    from wam4d.models.policy import load_policy
    from wam4d.train.augment import drop_state

    state = torch.ones(400, 3)
    dropped = drop_state({"state": state}, 0.25, torch.Generator().manual_seed(0))["state"]
    blank = (dropped == 0).all(1)
    assert ((dropped == 1) | blank[:, None]).all() and 0.18 < blank.float().mean() < 0.32
    assert (drop_state({"state": state}, 1.0, torch.Generator())["state"] == 0).all()
    Trainer(tiny_train_config(tmp_path / "blind", tiny_dataset, steps=2, state_dropout=1.0)).fit()
    policy = load_policy(tmp_path / "blind")
    assert policy.ignores_state
    image = np.zeros((*policy.dataset_hw, 3), dtype=np.uint8)
    acts = [policy.act(image, np.full(8, v, np.float32), policy.instructions[0], flow_steps=2, seed=1)
            for v in (0.0, 3.0)]
    assert np.array_equal(acts[0], acts[1])
