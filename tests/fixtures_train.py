"""Session fixtures of the train stage: a tiny trained run for the eval tests."""

from pathlib import Path

import pytest

from wam4d.config import TrainConfig


def tiny_train_config(output: Path, dataset: Path, cache: Path | str = "", **overrides) -> TrainConfig:
    """A few-second training config on the tiny fixtures (32 px, 4x4 tokens, tiny DiT)."""
    base = dict(dataset=str(dataset), cache=str(cache), output=str(output),
                mode="cached" if cache else "baseline", preset="tiny", image_size=32, patch=8,
                future_frames=2, frame_stride=2, action_chunk=4, steps=4, batch_size=4,
                num_workers=0, log_every=2, val_every=2, ckpt_every=2, keep_last=2, val_windows=8,
                ema=0.9, seed=0, threads=1, val_fraction=0.25)
    base.update(overrides)
    return TrainConfig(**base)


# the wan backbone at test size: 64 px -> the residual VAE's 16x -> 4x4 latents, transformer
# patch 1 -> a 4x4 token grid per latent frame; 5 window frames (1 + 4) -> 2 latent frames
TINY_WAN_ARGS = {"init": "random", "transformer": {"patch_size": [1, 1, 1]}}


def tiny_wan_config(output: Path, dataset: Path, cache: Path | str = "", **overrides) -> TrainConfig:
    """A few-second ``wan`` training config on the tiny fixtures (2 blocks of width 24)."""
    base = dict(backbone="wan", preset="default", backbone_args=TINY_WAN_ARGS, image_size=64,
                patch=16, future_frames=4, frame_stride=1, action_chunk=4, steps=3, log_every=1,
                val_every=3, ckpt_every=2, batch_size=2, val_windows=2)
    return tiny_train_config(output, dataset, cache, **{**base, **overrides})


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory, tiny_dataset, tiny_cache) -> Path:
    """A run directory trained for 4 steps in cached mode on ``tiny_dataset`` + ``tiny_cache``.

    Load it with ``wam4d.models.policy.load_policy(path)``. Treat it as read-only.
    """
    from wam4d.train.trainer import train

    out = tmp_path_factory.mktemp("train") / "run"
    train(tiny_train_config(out, tiny_dataset, tiny_cache))
    return out


@pytest.fixture(scope="session")
def train_cache(tmp_path_factory, tiny_dataset) -> Path:
    """A cheap cache of ``tiny_dataset`` (random teacher, 16-frame clips) for trainer tests."""
    from wam4d.config import ExtractConfig
    from wam4d.extract.job import extract

    out = tmp_path_factory.mktemp("train_cache") / "cache"
    extract(ExtractConfig(dataset=str(tiny_dataset), output=str(out), teacher="random",
                          teacher_args={"patch": 16, "dim": 16}, clip_frames=16))
    return out
