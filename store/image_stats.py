"""Image statistics of a LeRobot dataset recomputed in float over its decoded frames.

lerobot 0.4.4 computes the statistics of image and video features on uint8
pixels: the squares in its running variance overflow, so ``meta/stats.json``
says std ≈ 0.001–0.007 where the frames' std in [0, 1] is ≈ 0.2, and the
per-episode parts (``stats/<key>/*`` columns of ``meta/episodes/``) say 0.
A policy normalising images with them (LeRobot ACT, Diffusion) would scale its
inputs by ~100. :func:`rewrite_image_stats` decodes every frame of every
episode (exact, no sampling), computes each episode's statistics with lerobot's
own ``get_feature_stats`` on float32 frames in [0, 1] (lerobot's layout:
per channel, shape ``[3, 1, 1]``; ``count`` = frames), merges them with
lerobot's ``aggregate_stats`` (mean, std, min, max exact; quantiles are
frame-weighted means of the episodes', as lerobot does) and rewrites both.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from wam4d.errors import Wam4dError
from wam4d.store.dataset_meta import camera_keys, read_info

EPISODES_DIR = Path("meta") / "episodes"


def _episode_tables(root: Path) -> list[tuple[Path, Any]]:
    import pyarrow.parquet as pq

    files = sorted((root / EPISODES_DIR).glob("*/*.parquet"))
    if not files:
        raise Wam4dError(f"{root / EPISODES_DIR}: no episode metadata (*.parquet); not a LeRobot v3 dataset")
    return [(f, pq.read_table(f)) for f in files]


def _episode_rows(tables: list[tuple[Path, Any]]) -> list[dict[str, Any]]:
    rows = [r for _, t in tables for r in t.drop_columns(
        [c for c in t.column_names if c.startswith("stats/")]).to_pylist()]
    return sorted(rows, key=lambda r: r["episode_index"])


def _video_frames(root: Path, info: dict[str, Any], key: str,
                  rows: list[dict[str, Any]]) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(episode, uint8 [n, H, W, 3])`` decoding each video file once, in order."""
    import av

    fps = info["fps"]
    files: dict[tuple[int, int], dict[int, tuple[int, int]]] = {}
    for r in rows:
        start = round(r[f"videos/{key}/from_timestamp"] * fps)
        where = files.setdefault((r[f"videos/{key}/chunk_index"], r[f"videos/{key}/file_index"]), {})
        for i in range(r["length"]):
            where[start + i] = (r["episode_index"], i)
    lengths = {r["episode_index"]: r["length"] for r in rows}
    for (chunk, file), where in files.items():
        path = root / info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
        if not path.exists():
            raise Wam4dError(f"{path}: video of {key} missing; re-collect the dataset")
        pending: dict[int, list[np.ndarray]] = {ep: [] for ep, _ in where.values()}
        with av.open(str(path)) as container:
            for frame in container.decode(container.streams.video[0]):
                slot = where.get(round(frame.time * fps))
                if slot is None or slot[0] not in pending:
                    continue
                ep = slot[0]
                pending[ep].append(frame.to_ndarray(format="rgb24"))
                if len(pending[ep]) == lengths[ep]:
                    yield ep, np.stack(pending.pop(ep))
        if pending:
            ep = min(pending)
            raise Wam4dError(f"{path}: episode {ep} of {key} decodes to {len(pending[ep])} of its "
                             f"{lengths[ep]} frames (incomplete: episodes {sorted(pending)}); "
                             "re-collect the dataset")


def _image_frames(root: Path, info: dict[str, Any], key: str,
                  rows: list[dict[str, Any]]) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(episode, uint8 [n, H, W, 3])`` from the PNG bytes of the frame tables."""
    import pyarrow.parquet as pq
    from PIL import Image

    files = sorted({(r["data/chunk_index"], r["data/file_index"]) for r in rows})
    for chunk, file in files:
        path = root / info["data_path"].format(chunk_index=chunk, file_index=file)
        table = pq.read_table(path, columns=[key, "episode_index", "frame_index"])
        eps = np.asarray(table.column("episode_index"))
        order = np.lexsort((np.asarray(table.column("frame_index")), eps))
        images = table.column(key).to_pylist()
        for ep in np.unique(eps):
            idx = order[eps[order] == ep]
            yield int(ep), np.stack([np.asarray(Image.open(io.BytesIO(images[i]["bytes"])).convert("RGB"))
                                     for i in idx])


def episode_image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """lerobot's statistics of uint8 ``[n, H, W, 3]`` frames, in float in [0, 1]: ``[3, 1, 1]`` each."""
    from lerobot.datasets.compute_stats import get_feature_stats

    chw = frames.transpose(0, 3, 1, 2) / 255.0  # float64: float32 sums drift by ~1e-4 here
    stats = get_feature_stats(chw, axis=(0, 2, 3), keepdims=True)
    return {k: v if k == "count" else np.squeeze(v, axis=0) for k, v in stats.items()}


def compute_image_stats(root: str | Path) -> tuple[dict[str, dict[str, np.ndarray]],
                                                   dict[int, dict[str, dict[str, np.ndarray]]]]:
    """``(dataset stats, {episode: stats})`` of every image/video feature of ``root``."""
    from lerobot.datasets.compute_stats import aggregate_stats

    root = Path(root)
    info = read_info(root)
    rows = _episode_rows(_episode_tables(root))
    per_episode: dict[int, dict[str, dict[str, np.ndarray]]] = {r["episode_index"]: {} for r in rows}
    for key in camera_keys(info):
        read = _video_frames if info["features"][key]["dtype"] == "video" else _image_frames
        for ep, frames in read(root, info, key, rows):
            per_episode[ep][key] = episode_image_stats(frames)
        missing = [ep for ep, s in per_episode.items() if key not in s]
        if missing:
            raise Wam4dError(f"{root}: no frames of {key} found for episode(s) {missing}; re-collect the dataset")
    dataset = aggregate_stats([per_episode[ep] for ep in sorted(per_episode)]) if info["features"] else {}
    return dataset, per_episode


def rewrite_image_stats(root: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """Replace the image features' stats of ``meta/stats.json`` and ``meta/episodes/``; returns them.

    Other features' statistics are left as lerobot wrote them (they are computed
    in float and correct).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.utils import load_stats, write_stats

    root = Path(root)
    dataset, per_episode = compute_image_stats(root)
    keys = camera_keys(read_info(root))
    stats = load_stats(root) or {}
    stats.update({k: dataset[k] for k in keys})
    write_stats(stats, root)
    for path, table in _episode_tables(root):
        eps = table.column("episode_index").to_pylist()
        for key in keys:
            for name in dataset[key]:
                col = f"stats/{key}/{name}"
                if col not in table.column_names:
                    continue
                values = [per_episode[ep][key][name].tolist() for ep in eps]
                i = table.column_names.index(col)
                table = table.set_column(i, col, pa.array(values, type=table.schema.field(col).type))
        pq.write_table(table, path)
    return {k: dataset[k] for k in keys}
