"""Session fixtures of the extract stage: feature caches of the tiny collected dataset.

``tiny_cache`` is the geometric teacher's cache of ``tiny_dataset`` (feature
``trajectory``, 56 dims on the 8 x 8 token grid of the 128 px camera
``observation.images.corner3``, clips of 16 frames, every frame cached);
``tiny_oracle_cache`` the same with the oracle teacher. Treat both as
read-only: copy them before changing anything. :func:`write_lerobot_dataset`
writes a dataset as a new user brings one (``LeRobotDataset.create``, one
96 x 128 video camera, no sidecar).
"""

from pathlib import Path

import pytest

from wam4d.config import ExtractConfig, StoreConfig

TINY_CLIP_FRAMES = 16
LEROBOT_CAMERA = "observation.images.top"


def tiny_extract_config(dataset: Path, output: Path, **overrides) -> ExtractConfig:
    """The extraction config of the tiny caches (overrides for variants)."""
    base = dict(dataset=str(dataset), output=str(output), teacher="geometric",
                clip_frames=TINY_CLIP_FRAMES)
    base.update(overrides)
    return ExtractConfig(**base)


def _extract(dataset: Path, out: Path, **overrides) -> Path:
    from wam4d.extract.job import extract

    summary = extract(tiny_extract_config(dataset, out, **overrides), store=StoreConfig(fsync=False))
    assert not summary.failed, summary.failed
    return out


@pytest.fixture(scope="session")
def tiny_cache(tiny_dataset, tmp_path_factory) -> Path:
    """Geometric-teacher feature cache of ``tiny_dataset`` (path of the zarr group)."""
    return _extract(tiny_dataset, tmp_path_factory.mktemp("extract") / "cache_geometric")


@pytest.fixture(scope="session")
def tiny_oracle_cache(tiny_dataset, tmp_path_factory) -> Path:
    """Oracle-teacher feature cache of ``tiny_dataset``."""
    return _extract(tiny_dataset, tmp_path_factory.mktemp("extract") / "cache_oracle", teacher="oracle")


@pytest.fixture(scope="session")
def tiny_clips(tiny_dataset):
    """Decoded clips (with sidecar geometry) of ``tiny_dataset``: the first two of each episode,
    each with the oracle's trajectory field: a list of (clip, oracle field)."""
    from wam4d.extract.clips import read_clip
    from wam4d.extract.oracle import OracleTeacher
    from wam4d.extract.teacher import split_clips
    from wam4d.store.episodes import DatasetSource

    source = DatasetSource(tiny_dataset)
    key = source.camera_keys[0]
    oracle = OracleTeacher.from_args({})
    out = []
    for ep, length in enumerate(source.episode_lengths):
        for ids in split_clips(length, TINY_CLIP_FRAMES)[:2]:
            clip = read_clip(source, ep, key, ids, geometry=True)
            out.append((clip, oracle.field(clip)))
    return out


def token_motion(fld, patch: int = 16):
    """Per token of a reference field: (static [N], moving [N]) masks over the whole clip.

    Static: at every frame all the token's query points have a trajectory and
    none of them moves; moving: at every frame the token's points move by more
    than 0.02 scene units (max over their points) during the clip.
    """
    import numpy as np

    from wam4d.extract.fields import token_index

    tok = token_index(fld.query_uv, patch, fld.image_size[1])
    n_tok = tok.max() + 1
    pos = fld.positions()
    n = fld.num_frames
    here = pos[np.arange(n), :, np.arange(n)]
    motion = np.linalg.norm(pos - here[:, :, None], axis=-1).max(-1)  # [F, Q]
    per_tok = np.stack([motion[:, tok == i].max(1) for i in range(n_tok)], 1)  # [F, N]
    valid = np.stack([fld.valid[:, tok == i].all(1) for i in range(n_tok)], 1)
    return (per_tok < 1e-6).all(0) & valid.all(0), (per_tok > 0.02).all(0)


def destination_hits(fld, feats, patch: int = 16) -> tuple[int, int]:
    """(hits, sources): first-frame tokens on moving points whose most cosine-similar last-frame
    token holds some of those same points (per the reference field ``fld``)."""
    import numpy as np

    from wam4d.extract.fields import token_index

    h, w = fld.image_size
    tok = token_index(fld.query_uv, patch, w)
    pos = fld.positions()
    moving = np.linalg.norm(pos[0] - pos[0, :, :1], axis=-1).max(-1) > 0.01  # [Q]
    unit = feats / (np.linalg.norm(feats, axis=-1, keepdims=True) + 1e-12)
    sim = unit[0] @ unit[-1].T
    hits = sources = 0
    for i in range(tok.max() + 1):
        pts = np.flatnonzero(tok == i)
        seen = fld.visible[0, pts, -1]
        if moving[pts].mean() < 0.75 or seen.mean() < 0.5:
            continue
        end = np.clip(np.rint(fld.tracks_uv[0, pts[seen], -1]), 0, [w - 1, h - 1]).astype(np.int64)
        sources += 1
        hits += int(sim[i].argmax() in set(token_index(end, patch, w).tolist()))
    return hits, sources


def write_lerobot_dataset(root, episodes=4, length=24):
    """A LeRobotDataset v3 with one 96x128 video camera, 14-d state and 7-d actions at 30 fps."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    feats = {LEROBOT_CAMERA: {"dtype": "video", "shape": (96, 128, 3), "names": ["height", "width", "channels"]},
             "observation.state": {"dtype": "float32", "shape": (14,), "names": None},
             "action": {"dtype": "float32", "shape": (7,), "names": None}}
    ds = LeRobotDataset.create("local/aloha_like", fps=30, features=feats, root=root, use_videos=True,
                               vcodec="h264")
    rng = np.random.default_rng(0)
    for ep in range(episodes):
        for i in range(length):
            img = np.full((96, 128, 3), 60, np.uint8)
            x = (4 * i + 9 * ep) % 100
            img[30:54, x:x + 24] = (220, 40, 40)
            img[70:80, 100 - x // 2:120 - x // 2] = (40, 200, 60)
            ds.add_frame({LEROBOT_CAMERA: img, "observation.state": rng.normal(size=14).astype(np.float32),
                          "action": rng.normal(size=7).astype(np.float32), "task": "move the block"})
        ds.save_episode(parallel_encoding=False)
    ds.finalize()
    return root
