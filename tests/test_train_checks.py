"""The warnings a training run must give: a validation split too small, an alignment loss that
does not move, a validation loss far above the training loss (each logged by ``train`` and read
back from the run directory by ``run_warnings``)."""

import logging

import pytest
from fixtures_train import tiny_train_config

from wam4d.train.checks import (
    MIN_VAL_EPISODES,
    MIN_VAL_WINDOWS,
    read_metrics,
    run_warnings,
    small_split,
    split_warnings,
)
from wam4d.train.trainer import train


def trained(tmp_path, name, dataset, cache, caplog, **kw):
    """A tiny cached run; returns its directory and the warnings ``train`` logged."""
    out = tmp_path / name
    with caplog.at_level(logging.WARNING, logger="wam4d.train"):
        caplog.clear()
        train(tiny_train_config(out, dataset, cache, **kw))
    return out, [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]


@pytest.fixture(scope="module")
def overfit_run(tmp_path_factory, tiny_dataset, train_cache):
    """200 steps on two training episodes, no EMA: the action loss falls to a fifth of the
    validation loss, and the alignment losses move."""
    out = tmp_path_factory.mktemp("overfit") / "run"
    warnings: list[str] = []
    handler = logging.Handler(logging.WARNING)
    handler.emit = lambda record: warnings.append(record.getMessage())
    logger = logging.getLogger("wam4d.train")
    logger.addHandler(handler)
    try:
        train(tiny_train_config(out, tiny_dataset, train_cache, ema=0.0, lr=3e-3, steps=200,
                                log_every=20, val_every=50, ckpt_every=200, val_fraction=0.5))
    finally:
        logger.removeHandler(handler)
    return out, warnings


def test_an_alignment_loss_that_does_not_move_is_reported(tmp_path, tiny_dataset, train_cache, caplog):
    out, logged = trained(tmp_path, "frozen", tiny_dataset, train_cache, caplog, lr=0.0, steps=8,
                          log_every=4, val_every=4, ckpt_every=8)
    flat = [w for w in logged if "does not move" in w]
    assert [w.split(" does not move")[0] for w in flat] == ["train: loss/motion", "train: loss/dest"]
    rows = read_metrics(out / "metrics.jsonl")
    first, last = rows[0]["loss/motion"], rows[-1]["loss/motion"]
    assert abs(last - first) / first < 0.05 and f"{first:.4g} at step 4" in flat[0]
    assert [w for w in run_warnings(out) if "does not move" in w] == flat  # the report reads the same


def test_validation_far_above_training_is_reported_and_moving_losses_are_not(overfit_run):
    out, logged = overfit_run
    gap = [w for w in logged if "validation loss far above" in w]
    assert len(gap) == 1 and "action" in gap[0] and "at step 200" in gap[0], logged
    last = read_metrics(out / "metrics.jsonl")[-1]
    assert last["val/action"] > 2 * last["loss/action"]
    assert not [w for w in logged if "does not move" in w]  # the alignment losses moved
    assert run_warnings(out) == logged


def test_no_validation_gap_warning_when_validation_is_close(tmp_path, tiny_dataset, train_cache, caplog):
    out, logged = trained(tmp_path, "short", tiny_dataset, train_cache, caplog)
    last = read_metrics(out / "metrics.jsonl")[-1]
    assert all(last[k] < 2 * last["loss/" + k[4:]] for k in last if k.startswith("val/"))
    assert not [w for w in logged if "validation loss far above" in w]


def test_a_split_too_small_for_validation_is_reported(tmp_path, tiny_dataset, train_cache, caplog):
    """The tiny dataset (4 episodes) holds out one: too few episodes and windows to validate on."""
    _, logged = trained(tmp_path, "small", tiny_dataset, train_cache, caplog, steps=2, log_every=2,
                        val_every=2, ckpt_every=2)
    split = [w for w in logged if w.startswith("train split")]
    assert len(split) == 2, logged
    assert "1 of 4 episodes held out (train.val_fraction 0.25)" in split[0]
    assert "8 validation windows" in split[1]


def test_a_large_enough_split_gives_no_warning():
    meta = {"split": {"train": list(range(72)), "val": list(range(72, 80))},
            "windows": {"train": 5000, "val": 256}}
    assert split_warnings(meta, 0.1) == []
    assert split_warnings({**meta, "split": {"train": [0, 1, 2], "val": []}}, 0.0) == []  # none asked
    few = {"split": {"train": list(range(9)), "val": list(range(MIN_VAL_EPISODES - 1))},
           "windows": {"train": 500, "val": MIN_VAL_WINDOWS - 1}}
    assert len(split_warnings(few, 0.25)) == 2
    assert small_split(80, 8, 0.1) == "" and small_split(10, 1, 0.1).startswith("1 of 10 episodes")
