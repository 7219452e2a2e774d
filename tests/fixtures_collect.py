"""Session fixtures of the collect stage: one tiny real dataset shared by all tests."""

from pathlib import Path

import pytest

from wam4d.config import CollectConfig

TINY_TASKS = ("reach-v3", "button-press-v3")


def tiny_collect_config(output: Path, **overrides) -> CollectConfig:
    base = dict(output=str(output), tasks=TINY_TASKS, episodes_per_task=2, horizon=150,
                image_size=128, cameras=("corner3",), workers=2, seed=0)
    base.update(overrides)
    return CollectConfig(**base)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """2 tasks x 2 scripted episodes at 128 px, camera corner3, with geometry sidecar.

    The dataset's ``.parts`` work directory is kept beside it (``<root>.parts``).
    Treat the dataset as read-only: copy it before changing anything.
    """
    from wam4d.collect.job import collect

    out = tmp_path_factory.mktemp("collect") / "dataset"
    collect(tiny_collect_config(out))
    return out


@pytest.fixture(scope="session")
def recollected_dataset(tiny_dataset, tmp_path_factory) -> Path:
    """``tiny_dataset`` collected again with fewer episodes (its first three recordings,
    assembled by collect itself): another dataset of the same tasks, cameras and seeds."""
    import json

    from wam4d.collect.job import assemble

    parts = tiny_dataset.with_name("dataset.parts")
    markers = [json.loads((parts / f"slot_{k:06d}" / "done.json").read_text()) for k in range(3)]
    out = tmp_path_factory.mktemp("recollect") / "dataset"
    assemble(tiny_collect_config(out), parts, out, markers, 0.0)
    return out
