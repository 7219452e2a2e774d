"""What training trusts: every dataset byte re-hashed before the first step, checkpoints that
cannot be loaded without their checksum, and a resume only on the data the run was trained on."""

import logging
import os
import shutil

import pytest
import torch
from fixtures_train import tiny_train_config

from wam4d.errors import Wam4dError
from wam4d.models import checkpoint as ck
from wam4d.models.policy import load_policy
from wam4d.store import dataset_id
from wam4d.train.trainer import Trainer, train


def _flip_a_byte_keeping_the_mtime(path):
    st = path.stat()
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))  # as `touch -r` would
    assert path.stat().st_mtime_ns == st.st_mtime_ns and path.stat().st_size == st.st_size


@pytest.mark.parametrize("mode", ["baseline", "cached"])
def test_training_refuses_a_video_that_rotted_with_its_size_and_mtime_kept(
        tmp_path, tiny_dataset, train_cache, mode):
    """The size + mtime shortcut let one flipped byte of an mp4 through (training ran on it);
    training now hashes every byte and names the file against the record that vouched for it."""
    data = tmp_path / "dataset"
    shutil.copytree(tiny_dataset, data)  # copytree keeps modification times
    video = sorted((data / "videos").rglob("*.mp4"))[0]
    assert dataset_id.identity(data)["digest"] == dataset_id.identity(tiny_dataset)["digest"]
    _flip_a_byte_keeping_the_mtime(video)
    assert dataset_id.identity(data)["digest"] == dataset_id.identity(tiny_dataset)["digest"]  # unseen
    cache = train_cache if mode == "cached" else ""
    if cache:  # the cache's record is the one that vouches here
        (data / dataset_id.IDENTITY_FILE).unlink()
    with pytest.raises(Wam4dError, match="changed content without changing size or modification time"
                       rf".*{video.relative_to(data).as_posix()}.*bit rot"):
        Trainer(tiny_train_config(tmp_path / "run", data, cache, mode=mode))
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_a_checkpoint_without_its_checksum_is_refused_unless_it_predates_them(tmp_path, tiny_checkpoint,
                                                                              caplog):
    run = tmp_path / "run"
    shutil.copytree(tiny_checkpoint, run)
    path = ck.resolve(run)
    state = ck.load_checkpoint(path)
    assert state["format"] == ck.FORMAT >= ck.SHA256_FORMAT
    _flip_a_byte_keeping_the_mtime(path)
    ck.hash_path(path).unlink()  # the damage and the checksum that would show it, both
    for load in (ck.load_checkpoint, load_policy):
        with pytest.raises(Wam4dError, match=r"\.sha256 is missing, so its bytes cannot be verified"):
            load(path)
    legacy = {**state, "format": 1}  # written before checkpoints carried a checksum
    torch.save(legacy, path)
    logging.getLogger("wam4d").addHandler(caplog.handler)
    try:
        assert ck.load_checkpoint(path)["step"] == state["step"]
    finally:
        logging.getLogger("wam4d").removeHandler(caplog.handler)
    assert "written before checkpoints carried a checksum" in caplog.text


def test_resume_refuses_a_recollected_dataset(tmp_path, tiny_dataset, recollected_dataset):
    """A baseline run (no cache to compare) resumed silently on re-collected data; the checkpoint
    now records its dataset's identity."""
    cfg = tiny_train_config(tmp_path / "run", tiny_dataset, steps=2, ckpt_every=2)
    train(cfg)
    recorded = ck.load_checkpoint(tmp_path / "run")["meta"]["dataset"]["identity"]
    assert recorded["digest"] == dataset_id.identity(tiny_dataset)["digest"]
    with pytest.raises(Wam4dError, match=f"trained on a dataset with identity {recorded['digest']}"):
        Trainer(tiny_train_config(tmp_path / "run", recollected_dataset, steps=4), resume=True)
    assert Trainer(tiny_train_config(tmp_path / "run", tiny_dataset, steps=4), resume=True).step_idx == 2
