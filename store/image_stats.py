"""Image statistics of a LeRobot dataset recomputed in float over its decoded frames.

lerobot 0.4.4 computes the statistics of image and video features on uint8
pixels: the squares in its running variance overflow, so ``meta/stats.json``
says std ≈ 0.001–0.007 where the frames' std in [0, 1] is ≈ 0.2, and the
per-episode parts (``stats/<key>/*`` columns of ``meta/episodes/``) say 0.
A policy normalising images with them (LeRobot ACT, Diffusion) would scale its
inputs by ~100. :func:`rewrite_image_stats` decodes every frame of every
episode (PyAV for videos, PIL for PNG frames; no sampling), counts the uint8
levels per channel and derives the statistics from the counts, which is exact
in float64 and needs no float copy of the frames: mean, std, min, max and the
quantiles lerobot stores, in [0, 1], per channel in lerobot's layout (shape
``[3, 1, 1]``; ``count`` = frames), for each episode and for the dataset (its
summed counts, so dataset quantiles are exact too). numpy, PyAV and pyarrow
only (no torch); lerobot reads the result with ``load_stats``.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from wam4d.errors import Wam4dError
from wam4d.store.dataset_meta import camera_keys, read_info

EPISODES_DIR = Path("meta") / "episodes"
STATS_FILE = Path("meta") / "stats.json"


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


QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # lerobot's q01 ... q99


def pixel_histogram(frames: np.ndarray) -> np.ndarray:
    """Counts of each uint8 level per channel of ``[n, H, W, 3]`` frames: int64 ``[3, 256]``."""
    return np.stack([np.bincount(frames[..., c].ravel(), minlength=256) for c in range(frames.shape[-1])])


def stats_of_histogram(hist: np.ndarray, frames: int) -> dict[str, np.ndarray]:
    """lerobot's image statistics, in float in [0, 1], of a ``[3, 256]`` level histogram.

    Exact: mean, std (population), min, max of the pixel values; ``q..`` are
    the lowest levels whose cumulative share reaches the quantile (lerobot
    interpolates within its bins instead: the two differ by < 1/255).
    """
    levels = np.arange(256) / 255.0
    total = hist.sum(axis=1)
    mean = hist @ levels / total
    var = hist @ levels**2 / total - mean**2
    seen = hist > 0
    out = {"min": levels[seen.argmax(axis=1)], "max": levels[255 - seen[:, ::-1].argmax(axis=1)],
           "mean": mean, "std": np.sqrt(np.maximum(var, 0.0))}
    share = np.cumsum(hist, axis=1) / total[:, None]
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = levels[(share >= q - 1e-12).argmax(axis=1)]
    stats = {k: v.reshape(3, 1, 1) for k, v in out.items()}
    stats["count"] = np.array([frames])
    return stats


def compute_image_stats(root: str | Path) -> tuple[dict[str, dict[str, np.ndarray]],
                                                   dict[int, dict[str, dict[str, np.ndarray]]]]:
    """``(dataset stats, {episode: stats})`` of every image/video feature of ``root``, from every frame."""
    root = Path(root)
    info = read_info(root)
    rows = _episode_rows(_episode_tables(root))
    per_episode: dict[int, dict[str, dict[str, np.ndarray]]] = {r["episode_index"]: {} for r in rows}
    dataset = {}
    for key in camera_keys(info):
        read = _video_frames if info["features"][key]["dtype"] == "video" else _image_frames
        hist, frames = np.zeros((3, 256), np.int64), 0
        for ep, ep_frames in read(root, info, key, rows):
            ep_hist = pixel_histogram(ep_frames)
            per_episode[ep][key] = stats_of_histogram(ep_hist, len(ep_frames))
            hist, frames = hist + ep_hist, frames + len(ep_frames)
        missing = [ep for ep, s in per_episode.items() if key not in s]
        if missing:
            raise Wam4dError(f"{root}: no frames of {key} found for episode(s) {missing}; re-collect the dataset")
        dataset[key] = stats_of_histogram(hist, frames)
    return dataset, per_episode


def rewrite_image_stats(root: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """Replace the image features' stats of ``meta/stats.json`` and ``meta/episodes/``; returns them.

    Other features' statistics are left as lerobot wrote them (they are computed
    in float and correct).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    dataset, per_episode = compute_image_stats(root)
    keys = camera_keys(read_info(root))
    path = root / STATS_FILE
    stats = json.loads(path.read_text()) if path.exists() else {}
    stats.update({k: {name: v.tolist() for name, v in dataset[k].items()} for k in keys})
    path.write_text(json.dumps(stats, indent=4))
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
