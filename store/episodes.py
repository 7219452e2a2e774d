"""The one reader of a LeRobotDataset (v3): frames, state, action, task and sidecar geometry.

:class:`DatasetSource` opens a local dataset once (never downloading: its
layout is checked first). It decodes frames through lerobot's own
``decode_video_frames`` (pyav backend by default) at the timestamps the
dataset records, image features from their stored PNG/JPEG bytes; it reads the
per-frame values (state, action: :meth:`DatasetSource.steps`) and the task of
every frame from the dataset's frame files with pyarrow, the episode index and
task table through lerobot's public metadata, and for simulator datasets the
geometry sidecar slice of the same frames. Every stage reads a dataset through
it: the extract stage builds teacher clips from it, the trainer's windows (and
the statistics computed from them), online mode and the analyses read through it.
"""

from __future__ import annotations

import functools
import io
import warnings
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from wam4d.errors import Wam4dError
from wam4d.progress import get_logger
from wam4d.store.dataset_meta import (
    LEGACY_PRIVILEGED_KEY,
    PRIVILEGED_STATE_KEY,
    camera_keys,
    camera_name,
    read_collect_provenance,
    read_info,
)
from wam4d.store.geometry import SIDECAR_NAME, ClipGeometry

TOLERANCE_S = 1e-4  # lerobot's default frame-timestamp tolerance

log = get_logger("wam4d.store")


def check_layout(root: str | Path) -> dict[str, Any]:
    """Refuse a directory that is not a complete local LeRobot v3 dataset, naming what is
    missing; returns its ``meta/info.json``.

    Checked before lerobot is called: lerobot fetches missing metadata, frame
    or video files from the Hugging Face Hub, taking the path for a repo id.
    wam4d never downloads.
    """
    root = Path(root)
    fix = ("wam4d reads datasets from disk only and never downloads: copy the complete dataset "
           "there, point to its root, or re-create it with `wam4d collect`")
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such dataset directory; {fix}")
    info = read_info(root)
    version = str(info.get("codebase_version", "?"))
    if not version.startswith("v3"):
        raise FileNotFoundError(f"{root}: a LeRobot {version} dataset; wam4d reads v3.0 (convert it "
                                "with `python -m lerobot.datasets.v30.convert_dataset_v21_to_v30`)")
    episodes = sorted((root / "meta" / "episodes").glob("chunk-*/*.parquet"))
    missing = [rel for rel in ("meta/tasks.parquet",) if not (root / rel).is_file()]
    if not episodes:
        missing.append("meta/episodes/ (the episode index)")
    videos = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    for top, needed in (("data", True), ("videos", bool(videos))):
        if needed and not (root / top).is_dir():
            missing.append(f"{top}/ (the {'frame parquet' if top == 'data' else 'video'} files)")
    if not missing:
        files = set().union(*episode_files(root, info).values())
        absent = sorted(f for f in files if not (root / f).is_file())
        missing += absent[:5] + ([f"... ({len(absent)} files in all)"] if len(absent) > 5 else [])
    if missing:
        raise FileNotFoundError(f"{root}: not a complete LeRobot v3 dataset, missing: "
                                f"{', '.join(missing)}; {fix}")
    return info


def episode_files(root: str | Path, info: dict[str, Any]) -> dict[int, set[str]]:
    """The data and video files (paths relative to ``root``) each episode's frames lie in,
    from the dataset's episode index (``meta/episodes/``)."""
    import pyarrow.parquet as pq

    videos = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    names = ["episode_index", "data/chunk_index", "data/file_index"]
    names += [f"videos/{k}/{c}" for k in videos for c in ("chunk_index", "file_index")]
    out: dict[int, set[str]] = {}
    for path in sorted((Path(root) / "meta" / "episodes").glob("chunk-*/*.parquet")):
        cols = pq.read_table(path, columns=names).to_pydict()
        for row, ep in enumerate(cols["episode_index"]):
            files = {info["data_path"].format(chunk_index=cols["data/chunk_index"][row],
                                              file_index=cols["data/file_index"][row])}
            files.update(info["video_path"].format(
                video_key=k, chunk_index=cols[f"videos/{k}/chunk_index"][row],
                file_index=cols[f"videos/{k}/file_index"][row]) for k in videos)
            out[int(ep)] = files
    return out


@dataclass
class EpisodeSteps:
    """The per-frame values of one episode, in frame order."""

    values: dict[str, np.ndarray]  # feature key -> float32 [length, ...]
    task: str  # the episode's task string (its instruction); "" for an episode without frames

    def __len__(self) -> int:
        return len(next(iter(self.values.values()), ()))


class DatasetSource:
    """Read access to one LeRobotDataset (one per process)."""

    def __init__(self, root: str | Path, video_backend: str = "pyav"):
        self.root = Path(root)
        self.info = check_layout(self.root)
        self.video_backend = video_backend
        self._geometry_cache: tuple[tuple[int, str], Any] | None = None
        self._times: dict[int, np.ndarray] = {}

    # -- description --------------------------------------------------------
    @cached_property
    def collect(self) -> dict[str, Any] | None:
        """The collect stage's provenance of the dataset (None for a foreign one), read when
        first asked for."""
        return read_collect_provenance(self.root)

    @cached_property
    def meta(self) -> Any:
        from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

        repo_id = (self.collect or {}).get("config", {}).get("repo_id", "local/dataset")
        return LeRobotDatasetMetadata(repo_id, root=self.root)

    @property
    def repo_id(self) -> str:
        return str(self.meta.repo_id)

    @property
    def camera_keys(self) -> list[str]:
        return camera_keys(self.info)

    @property
    def num_episodes(self) -> int:
        return int(self.info["total_episodes"])

    @cached_property
    def episode_lengths(self) -> list[int]:
        eps = self.meta.episodes
        order = np.argsort(np.asarray(eps["episode_index"]))
        return [int(np.asarray(eps["length"])[i]) for i in order]

    def frame_shape(self, key: str) -> tuple[int, int]:
        """(height, width) of camera ``key`` as the dataset declares it."""
        feat = self.info["features"][key]
        names = feat.get("names") or ["height", "width", "channels"]
        shape = dict(zip(names, feat["shape"], strict=False))
        return int(shape.get("height", feat["shape"][0])), int(shape.get("width", feat["shape"][1]))

    def check_cameras(self, keys: list[str] | tuple[str, ...]) -> list[str]:
        """The camera keys to extract (all when empty); unknown keys fail naming the valid ones."""
        have = self.camera_keys
        if not keys:
            if not have:
                raise Wam4dError(f"{self.root}: the dataset has no camera (video or image) features")
            return have
        bad = [k for k in keys if k not in have]
        if bad:
            raise Wam4dError(f"{self.root}: camera key(s) {', '.join(bad)} not in the dataset "
                             f"(meta/info.json has {', '.join(have) or 'none'}); fix extract.cameras")
        return list(keys)

    # -- geometry -----------------------------------------------------------
    @property
    def sidecar_path(self) -> Path:
        return self.root / SIDECAR_NAME

    @property
    def has_geometry(self) -> bool:
        return (self.sidecar_path / "zarr.json").exists()

    @cached_property
    def sidecar(self) -> Any:
        """The geometry sidecar (:class:`wam4d.store.sidecar.Sidecar`, opened on first use)."""
        from wam4d.store.sidecar import Sidecar

        return Sidecar.open(self.sidecar_path)

    def sidecar_camera(self, key: str) -> str:
        """The sidecar (simulator) name of dataset camera ``key``."""
        return camera_name(key, self.collect)

    def geometry(self, episode: int, key: str, frame_ids: np.ndarray) -> ClipGeometry:
        """Sidecar geometry of ``frame_ids`` of one episode and camera (episodes read whole, kept one at a time)."""
        cam = self.sidecar_camera(key)
        if self._geometry_cache is None or self._geometry_cache[0] != (episode, cam):
            if cam not in self.sidecar.cameras:
                raise Wam4dError(f"{self.sidecar_path}: no camera {cam!r} for {key} (sidecar has "
                                 f"{', '.join(self.sidecar.cameras)})")
            geom = self.sidecar.episode(episode, cameras=[cam])
            if geom.length != self.episode_lengths[episode]:
                raise Wam4dError(f"{self.sidecar_path}: episode {episode} has {geom.length} frames, the "
                                 f"dataset {self.episode_lengths[episode]}; re-collect the dataset")
            self._geometry_cache = ((episode, cam), geom)
        geom = self._geometry_cache[1]
        frames = geom.cameras[cam]
        ids = np.asarray(frame_ids)
        return ClipGeometry(depth=frames.depth[ids], segmentation=frames.segmentation[ids], K=frames.K,
                            T_world_cam=frames.T_world_cam[ids], body_pos=geom.body_pos[ids],
                            body_quat=geom.body_quat[ids])

    # -- frames -------------------------------------------------------------
    def _episode_rows(self, episode: int, columns: list[str]) -> dict[str, list]:
        import pyarrow.parquet as pq

        path = self.root / self.meta.get_data_file_path(episode)
        table = pq.read_table(path, columns=["episode_index", "frame_index", *columns],
                              filters=[("episode_index", "==", episode)])
        rows = table.to_pydict()
        order = np.argsort(rows["frame_index"])
        return {c: [rows[c][i] for i in order] for c in columns}

    def timestamps(self, episode: int) -> np.ndarray:
        if episode not in self._times:
            self._times[episode] = np.asarray(self._episode_rows(episode, ["timestamp"])["timestamp"],
                                              dtype=np.float64)
        return self._times[episode]

    def frames(self, episode: int, key: str, frame_ids: np.ndarray) -> np.ndarray:
        """uint8 RGB ``[len(frame_ids), H, W, 3]`` of one episode and camera."""
        ids = np.asarray(frame_ids, dtype=np.int64)
        if self.info["features"][key]["dtype"] == "video":
            from lerobot.datasets.video_utils import decode_video_frames

            ep = self.meta.episodes[episode]
            path = self.root / self.meta.get_video_file_path(episode, key)
            start = float(ep[f"videos/{key}/from_timestamp"])
            ts = [start + float(t) for t in self.timestamps(episode)[ids]]
            try:
                with warnings.catch_warnings():  # torchvision's notice that its video API is deprecated
                    warnings.filterwarnings("ignore", message=".*video decoding and encoding capabilities")
                    out = decode_video_frames(path, ts, TOLERANCE_S, self.video_backend)
            except Exception as err:  # noqa: BLE001 - any decoder failure names the file
                raise Wam4dError(f"{path}: cannot decode episode {episode} frames "
                                 f"{ids[0]}..{ids[-1]} ({type(err).__name__}: {str(err)[:300]}); "
                                 "the video file is corrupt or truncated: re-collect or restore it") from err
            frames = (out.permute(0, 2, 3, 1).numpy() * 255.0).round().astype(np.uint8)
        else:
            from PIL import Image

            cells = self._episode_rows(episode, [key])[key]
            frames = np.stack([np.asarray(Image.open(io.BytesIO(cells[i]["bytes"])).convert("RGB"))
                               for i in ids])
        h, w = self.frame_shape(key)
        if frames.shape != (len(ids), h, w, 3):
            raise Wam4dError(f"{self.root}: episode {episode} {key}: decoded {list(frames.shape)}, "
                             f"expected [{len(ids)}, {h}, {w}, 3]")
        return frames

    # -- state, action, task ------------------------------------------------
    @cached_property
    def tasks(self) -> list[str]:
        """The task strings (instructions) by task index, as ``meta/tasks.parquet`` lists them."""
        return [str(t) for t in self.meta.tasks.index]

    def steps(self, episodes: list[int], keys: list[str] | tuple[str, ...]) -> dict[int, EpisodeSteps]:
        """The numeric per-frame features ``keys`` (state, action) and the task of each of
        ``episodes``, in frame order, read once from the dataset's frame files (``data/``)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        wanted = sorted({int(e) for e in episodes})
        if not wanted:
            return {}
        columns = ["episode_index", "frame_index", "task_index", *keys]
        paths = sorted((self.root / "data").glob("*/*.parquet"))
        table = pa.concat_tables([pq.read_table(p, columns=columns, filters=[("episode_index", "in", wanted)])
                                  for p in paths])  # data files in order, as lerobot reads them
        ep_col = table.column("episode_index").to_numpy()
        frame_col = table.column("frame_index").to_numpy()
        task_col = table.column("task_index").to_numpy()
        values = {k: np.stack(table.column(k).to_numpy(zero_copy_only=False)).astype(np.float32)
                  if len(table) else np.zeros((0,), np.float32) for k in keys}
        out: dict[int, EpisodeSteps] = {}
        for ep in wanted:
            rows = np.nonzero(ep_col == ep)[0]
            rows = rows[np.argsort(frame_col[rows])]
            task = self.tasks[int(task_col[rows[0]])] if len(rows) else ""
            out[ep] = EpisodeSteps({k: v[rows] for k, v in values.items()}, task)
        return out


@dataclass
class DatasetInfo:
    """What a stage needs to know about a LeRobotDataset (from its own metadata)."""

    root: str
    repo_id: str
    fps: float
    camera: str
    cameras: list[str]
    frame_hw: tuple[int, int]
    state_key: str
    action_key: str
    state_dim: int  # values the model sees (after state_index)
    action_dim: int
    episode_lengths: list[int]
    tasks: list[str]  # task names (collect provenance) or instruction strings
    codec: str = ""
    collect: dict[str, Any] | None = field(default=None, repr=False)
    state_index: tuple[int, ...] = ()  # the state values kept, of state_size; () = all
    state_size: int = 0  # values of the dataset's state feature


def inspect_dataset(root: str | Path, camera: str, state_key: str, action_key: str,
                    state_dims: tuple[int, ...] = ()) -> DatasetInfo:
    """What a stage reads of the dataset at ``root`` (its ``meta/info.json``, episode index
    and wam4d collect provenance when present); check the keys, naming the ``train.*``
    settings that choose them. ``state_dims``: the indices of the state feature the model
    sees (``()`` = all)."""
    root = Path(root)
    try:
        source = DatasetSource(root)  # checks the layout before lerobot is called: it would try the Hub
    except FileNotFoundError as err:
        raise Wam4dError(f"train.dataset: {err}") from None
    info = source.info
    feats = info["features"]
    cams = source.camera_keys
    if not cams:
        raise Wam4dError(f"train.dataset: {root} has no image or video feature to train on")
    cam = camera or cams[0]
    if cam not in cams:
        short = [c for c in cams if c.rsplit(".", 1)[-1] == cam]
        if len(short) != 1:
            raise Wam4dError(f"train.camera: dataset {root} has no camera {cam!r}; "
                             f"it has {', '.join(cams)}")
        cam = short[0]
    for name, key in (("state_key", state_key), ("action_key", action_key)):
        if key not in feats:
            raise Wam4dError(f"train.{name}: dataset {root} has no feature {key!r}; features: "
                             f"{', '.join(k for k in feats if k not in cams)}")
    if source.collect is not None and LEGACY_PRIVILEGED_KEY in feats:  # wam4d's, collected earlier
        _note_legacy_privileged_state(str(root))
    size = int(np.prod(feats[state_key]["shape"]))
    index = _state_index(state_dims, size, feats[state_key].get("names"), root)
    hw = source.frame_shape(cam)
    prov = source.collect
    lengths = source.episode_lengths
    if len(lengths) != source.num_episodes:
        raise Wam4dError(f"train.dataset: {root} lists {len(lengths)} episodes in meta/episodes but "
                         f"{source.num_episodes} in meta/info.json; re-create or repair the dataset")
    tasks = list(prov["tasks"]) if prov else []
    return DatasetInfo(root=str(root), repo_id=str((prov or {}).get("repo_id", root.name)),
                       fps=float(info["fps"]), camera=cam, cameras=cams, frame_hw=hw,
                       state_key=state_key, action_key=action_key,
                       state_dim=len(index) if index else size, state_index=index, state_size=size,
                       action_dim=int(np.prod(feats[action_key]["shape"])),
                       episode_lengths=lengths, tasks=tasks,
                       codec=str((prov or {}).get("codec", feats[cam].get("info", {}).get("video.codec", ""))),
                       collect=prov)


@functools.cache  # once per dataset and process
def _note_legacy_privileged_state(root: str) -> None:
    """Say that a dataset wam4d collected before the privileged state moved keeps it in LeRobot's
    observation namespace. wam4d reads it as before and never feeds that key to a policy; a stock
    LeRobot policy trained on it would. (In a dataset wam4d did not collect, the key is the
    dataset's own choice, and nothing is said.)"""
    log.warning("%s: the simulator's privileged state is stored as %s, which a stock LeRobot "
                "policy trained on this dataset takes as an input (wam4d never does); "
                "`wam4d collect --overwrite` records it again as %s", root,
                LEGACY_PRIVILEGED_KEY, PRIVILEGED_STATE_KEY)


def _state_index(dims: tuple[int, ...], size: int, names: Any, root: Path) -> tuple[int, ...]:
    """The checked ``train.state_dims`` (indices into a state of ``size`` values)."""
    dims = tuple(int(d) for d in dims)
    if not dims:
        return ()
    flat = list(names) if isinstance(names, list) and len(names) == size else [str(i) for i in range(size)]
    bad = [d for d in dims if not 0 <= d < size]
    if bad or len(set(dims)) != len(dims):
        listing = ", ".join(f"{i}: {n}" for i, n in enumerate(flat))
        raise Wam4dError(f"train.state_dims: {list(dims)} must be distinct indices of the {size}-value "
                         f"state of {root} ({listing})")
    return dims


def split_episodes(episodes: list[int], val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Reproducible episode-level train/val split (same episodes + seed -> same split).

    The input order does not matter. With ``val_fraction > 0`` and at least two
    episodes, validation gets at least one and training keeps at least one.
    """
    eps = sorted({int(e) for e in episodes})
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    n_val = int(round(len(eps) * val_fraction))
    if val_fraction > 0 and len(eps) >= 2:
        n_val = min(max(n_val, 1), len(eps) - 1)
    order = np.random.default_rng(seed).permutation(len(eps))
    val = sorted(eps[i] for i in order[:n_val])
    chosen = set(val)
    return [e for e in eps if e not in chosen], val
