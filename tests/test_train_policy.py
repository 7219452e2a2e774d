"""The Policy API on the tiny trained checkpoint (what evaluation codes against)."""

import shutil

import numpy as np
import pytest
import torch

from wam4d.errors import Wam4dError
from wam4d.models import checkpoint as ck
from wam4d.models.policy import load_policy, to_uint8


@pytest.fixture(scope="module")
def policy(tiny_checkpoint):
    return load_policy(tiny_checkpoint)


def _obs(tiny_dataset):
    from wam4d.store.episodes import DatasetSource

    src = DatasetSource(tiny_dataset)
    image = src.frames(2, src.camera_keys[0], np.array([0]))[0]
    return image, np.zeros(8, np.float32)


def test_policy_describes_itself(policy, tiny_checkpoint):
    assert policy.tasks == ["reach-v3", "button-press-v3"]
    assert policy.camera == "observation.images.corner3"
    assert policy.image_size == 128 and policy.model_hw == (32, 32)
    assert (policy.action_chunk, policy.future_frames, policy.frame_stride) == (4, 2, 2)
    assert policy.dataset_fps == 80 and policy.state_dim == 8 and policy.step == 4
    assert policy.instructions == ["press the button", "reach the goal position"]
    state = ck.load_checkpoint(tiny_checkpoint)
    ema = state["ema"]
    assert all(torch.equal(policy.model.state_dict()[k], ema[k]) for k in ema)  # EMA weights
    assert not all(torch.equal(ema[k], state["model"][k]) for k in ema)


def test_act_is_seeded_unnormalised_and_batched(policy, tiny_dataset):
    image, state = _obs(tiny_dataset)
    a = policy.act(image, state, "press the button", flow_steps=3, seed=1)
    b = policy.act(image, state, "press the button", flow_steps=3, seed=1)
    c = policy.act(image, state, "press the button", flow_steps=3, seed=2)
    assert a.shape == (4, 4) and a.dtype == np.float32 and np.array_equal(a, b)
    assert not np.array_equal(a, c)
    batch = policy.act_batch(np.stack([image, image]), np.stack([state, state]),
                             ["press the button", "press the button"], flow_steps=3, seed=1)
    assert batch.shape == (2, 4, 4)
    with pytest.raises(ValueError, match="128x128"):
        policy.act(image[:64], state, "press the button")


def test_a_batch_with_one_seed_per_row_draws_each_row_s_own_noise(policy, tiny_dataset):
    """Rows of a batch are different episodes: row b starts from the noise act(seed[b]) draws,
    so it equals the single call up to float rounding (bit for bit in a batch of one), and the
    result of a row does not depend on the others."""
    image, state = _obs(tiny_dataset)
    other = np.ascontiguousarray(image[::-1])
    one = policy.act(image, state, "press the button", flow_steps=3, seed=7)
    alone = policy.act_batch(image[None], state[None], ["press the button"], flow_steps=3, seed=[7])
    assert np.array_equal(alone[0], one)
    singles = [policy.act(img, state, "reach the goal position", flow_steps=3, seed=s)
               for img, s in ((image, 7), (other, 9))]
    batch = policy.act_batch(np.stack([image, other]), np.stack([state, state]),
                             ["reach the goal position"] * 2, flow_steps=3, seed=[7, 9])
    swapped = policy.act_batch(np.stack([other, image]), np.stack([state, state]),
                               ["reach the goal position"] * 2, flow_steps=3, seed=[9, 7])
    for b in range(2):
        np.testing.assert_allclose(batch[b], singles[b], rtol=0, atol=1e-5)
        np.testing.assert_allclose(swapped[1 - b], singles[b], rtol=0, atol=1e-5)
    assert np.abs(singles[0] - singles[1]).max() > 1e-2  # the rows really differ
    with pytest.raises(ValueError, match="2 generators for a batch of 1"):
        policy.act_batch(image[None], state[None], ["press the button"], seed=[1, 2])


def test_video_prediction_and_block_features(policy, tiny_dataset):
    image, state = _obs(tiny_dataset)
    video = policy.predict_video(image, state, "reach the goal position", flow_steps=2)
    assert video.shape == (2, 32, 32, 3) and video.dtype == np.uint8
    # samples=K is the mean of K generations from the seed's noise, drawn as one batch
    cond, st, text = policy._inputs(image[None], state[None], ["reach the goal position"])
    gen = torch.Generator().manual_seed(5)
    many, _ = policy.model.sample(cond.expand(3, *cond.shape[1:]), st.expand(3, -1),
                                  text.expand(3, -1), steps=1, generator=gen)
    mean = to_uint8(policy.model.decode_frames(many.mean(0, keepdim=True)))[0]
    got = policy.predict_video(image, state, "reach the goal position", flow_steps=1, samples=3, seed=5)
    assert np.array_equal(got, mean)
    assert not torch.equal(many[0], many[1])  # the draws differ (the mean is not one of them)
    feats = policy.block_features(image, state, "reach the goal position", [0, 1])
    assert set(feats) == {0, 1} and feats[1].shape == (3, 16, 32)
    future = np.stack([image, image])
    clean = policy.block_features(image, state, "reach", [1], future=future, t=0.0)
    assert not torch.allclose(clean[1][1:], feats[1][1:])  # future tokens follow the frames given
    assert torch.allclose(clean[1][0], policy.block_features(image, state, "reach", [1],
                                                             future=future, t=0.0)[1][0])
    with pytest.raises(ValueError, match="out of range"):
        policy.block_features(image, state, "reach", [2])
    assert torch.equal(policy.preprocess(image), policy.preprocess(image))


def test_load_policy_errors_name_the_path(tmp_path):
    with pytest.raises(Wam4dError, match="no checkpoint in"):
        load_policy(tmp_path)
    bad = tmp_path / "step_0000001.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(Wam4dError, match="cannot read the checkpoint"):
        load_policy(bad)


def test_corrupt_checkpoint_is_refused_naming_the_file(tiny_checkpoint, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_checkpoint, run)
    path = ck.latest_checkpoint(run)
    recorded = ck.hash_path(path)
    assert recorded.read_text().split() == [ck.file_sha256(path), path.name]
    raw = bytearray(path.read_bytes())
    middle = len(raw) // 2  # inside the tensor data: torch.load itself reads it without complaint
    raw[middle:middle + 64] = bytes(b ^ 0xFF for b in raw[middle:middle + 64])
    path.write_bytes(bytes(raw))
    for load in (ck.load_checkpoint, load_policy):
        with pytest.raises(Wam4dError) as err:
            load(run)
        msg = str(err.value)
        assert msg.startswith(f"{path}: checkpoint is corrupt") and recorded.name in msg
        assert "delete both files to fall back to the previous checkpoint" in msg
    path.unlink()
    recorded.unlink()  # as the message says: the previous checkpoint takes over
    assert ck.load_checkpoint(run)["step"] < int(path.stem.split("_")[1])


def test_checkpoint_from_before_hashes_still_loads(tiny_checkpoint, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_checkpoint, run)
    path = ck.latest_checkpoint(run)
    ck.hash_path(path).unlink()  # as written before checkpoints carried one (format 1)
    torch.save({**torch.load(path, weights_only=True), "format": 1}, path)
    assert ck.load_checkpoint(path)["step"] == 4
