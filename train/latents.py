"""``store.latents: true``: a frozen latent encoder's window latents, computed once.

A backbone with a learnt, frozen latent encoder (the Wan VAE of ``wan``)
otherwise encodes every batch's window frames in every step. The encoder is
causal: a window's latent j >= 1 depends on its first frame and on the frames
before it, so latents belong to a window (start frame, stride, length), not to
a frame. For every episode, the latents of every window start ``t`` (all
starts the dataset allows, whatever the split or the teacher's clips) are
encoded once, in float32 without autocast, and kept as one file per episode:

    <root>/<digest>/identity.json           what the digest covers (below)
    <root>/<digest>/episode_000003.npy      float32 [starts, 1 + m, N, z] (start t at row t)
    <root>/<digest>/episode_000003.json     its marker: shape, size, sha256 (written last)

``digest`` hashes the dataset's content identity, the camera, the model input
size, the window (``future_frames``, ``frame_stride``), the encoder's whole
configuration and the sha256 of its weights: any change gives another folder,
so runs that agree share the latents and nothing stale is ever read. ``root``
is ``store.latents_dir``, by default ``<train.cache>.latents`` beside the
feature cache. Like the feature cache's shards, every file a run reads is
checked against its marker before the first step; a damaged one is refused,
naming it (delete it and its marker to have it encoded again). Files are
written through a ``.partial`` name and renamed, then the marker: concurrent
runs (or DDP ranks, each encoding its share of the episodes) never read a torn
file.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from wam4d.configtools import ConfigError
from wam4d.errors import Wam4dError
from wam4d.fingerprint import digest
from wam4d.models.inputs import normalise_frames
from wam4d.progress import bar, get_logger
from wam4d.store.episodes import DatasetInfo
from wam4d.train.data import EpisodeArrays, WindowSpec
from wam4d.train.parallel import share

SCHEMA = 1
log = get_logger("wam4d.train")


def latent_encoder(model: nn.Module) -> nn.Module:
    """The frozen, learnt latent encoder of ``model``, or a config error naming the option."""
    latent = getattr(model, "latent", None)
    if latent is None or not hasattr(latent, "vae"):
        raise ConfigError(f"store.latents: the {type(model).__name__} backbone has no learnt latent "
                          "encoder (its latents are its pixels), so there is nothing to cache; "
                          "set store.latents: false")
    return latent


def weights_sha256(module: nn.Module) -> str:
    """sha256 over a module's state dict (names, dtypes, shapes and bytes, in key order)."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{list(t.shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def latent_identity(model: nn.Module, info: DatasetInfo, dataset_digest: str, spec: WindowSpec,
                    hw: tuple[int, int]) -> dict[str, Any]:
    """What a cached latent depends on (see the module docstring)."""
    encoder = latent_encoder(model)
    return {"schema": SCHEMA, "dataset": dataset_digest, "camera": info.camera, "model_hw": list(hw),
            "future_frames": spec.future_frames, "frame_stride": spec.frame_stride,
            "encoder": {"class": type(encoder.vae).__name__, "config": dict(model.cfg.vae),
                        "weights_sha256": weights_sha256(encoder.vae),
                        "output": "posterior mode, (z - latents_mean) / latents_std, float32"}}


def default_root(cache: str, output: str) -> Path:
    """``<train.cache>.latents`` (or ``<train.output>.latents`` without a cache path)."""
    base = Path(cache or output)
    return base.with_name(base.name + ".latents")


def _sha256(path: Path) -> str:
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


class LatentStore:
    """One content-addressed folder of window latents (see the module docstring)."""

    def __init__(self, root: str | Path, identity: dict[str, Any]):
        self.identity = identity
        self.digest = digest(identity, length=20)
        self.path = Path(root) / self.digest
        self.arrays: dict[int, np.ndarray] = {}

    def record(self) -> dict[str, str]:
        """What a checkpoint keeps of the store: its folder and digest."""
        return {"path": str(self.path.resolve()), "digest": self.digest}

    def file(self, ep: int) -> Path:
        return self.path / f"episode_{ep:06d}.npy"

    def marker(self, ep: int) -> Path:
        return self.path / f"episode_{ep:06d}.json"

    def missing(self, episodes: list[int]) -> list[int]:
        return [ep for ep in episodes if not self.marker(ep).is_file()]

    def encode(self, model: nn.Module, arrays: EpisodeArrays, spec: WindowSpec,
               starts: dict[int, np.ndarray], episodes: list[int], device: torch.device,
               batch: int = 8) -> None:
        """Encode and write the latents of every window start of ``episodes`` (``starts``: each
        episode's, :func:`~wam4d.train.data.window_starts`)."""
        self.path.mkdir(parents=True, exist_ok=True)
        ident = self.path / "identity.json"
        if not ident.is_file():
            _write_atomic(ident, json.dumps(self.identity, indent=1, sort_keys=True).encode())
        for ep in bar(episodes, desc="encode latents", unit="ep"):
            frames = arrays.frames[ep]
            mine = starts[ep]
            if len(mine) == 0:
                raise Wam4dError(f"store.latents: episode {ep} ({len(frames)} frames) holds no window "
                                 f"of {spec.span + 1} frames")
            out = []
            with torch.no_grad():
                for i in range(0, len(mine), batch):
                    ids = mine[i: i + batch, None] + spec.offsets[None]
                    x = normalise_frames(torch.from_numpy(frames[ids])).to(device)
                    out.append(model.encode_frames(x).float().cpu().numpy())
            data = np.concatenate(out)
            buf = _npy_bytes(data)
            _write_atomic(self.file(ep), buf)
            mark = {"episode": ep, "shape": list(data.shape), "starts": int(len(mine)),
                    "bytes": len(buf), "sha256": hashlib.sha256(buf).hexdigest(), "digest": self.digest}
            _write_atomic(self.marker(ep), json.dumps(mark, sort_keys=True).encode())

    def verify(self, episodes: list[int]) -> list[str]:
        """Problems of the files of ``episodes`` (missing, wrong size or sha256), one line each."""
        problems = []
        for ep in episodes:
            f, m = self.file(ep), self.marker(ep)
            try:
                mark = json.loads(m.read_text())
            except (OSError, ValueError) as err:
                problems.append(f"{m}: unreadable marker ({err})")
                continue
            if not f.is_file():
                problems.append(f"{f}: missing (its marker {m.name} is there)")
            elif f.stat().st_size != mark.get("bytes") or _sha256(f) != mark.get("sha256"):
                problems.append(f"{f}: content differs from its marker {m.name} (changed or damaged)")
        return problems

    def open(self, episodes: list[int], lengths: dict[int, int], starts: dict[int, np.ndarray]) -> None:
        """Memory-map the latents of ``episodes`` (verified first; see :meth:`verify`); each file
        holds a row for each of its episode's window ``starts``."""
        problems = self.verify(episodes)
        if problems:
            raise Wam4dError("store.latents: cached latents are damaged:\n  " + "\n  ".join(problems)
                             + "\ndelete each named file and its .json marker; the next run encodes "
                             "those episodes again")
        for ep in episodes:
            arr = np.load(self.file(ep), mmap_mode="r")
            if arr.shape[0] != len(starts[ep]):
                raise Wam4dError(f"store.latents: {self.file(ep)} holds {arr.shape[0]} window starts, "
                                 f"episode {ep} of {lengths[ep]} frames has "
                                 f"{len(starts[ep])}; delete it and its marker")
            self.arrays[ep] = arr

    def window(self, ep: int, t: int) -> np.ndarray:
        """The latents [1 + m, N, z] of the window starting at frame ``t`` of episode ``ep``."""
        return np.array(self.arrays[ep][t])


def _npy_bytes(data: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(data), allow_pickle=False)
    return buf.getvalue()


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f"{path.name}.{os.getpid()}.partial")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def prepare_latents(model: nn.Module, info: DatasetInfo, dataset_digest: str, arrays: EpisodeArrays,
                    spec: WindowSpec, hw: tuple[int, int], starts: dict[int, np.ndarray],
                    root: str | Path, device: torch.device | None = None) -> LatentStore:
    """The run's latent store: encoded on ``device`` (where the model is) where missing (under
    torch.distributed each rank its share of the episodes), then every file of the episodes of
    ``starts`` (episode -> every window start, :func:`~wam4d.train.data.window_starts`; the
    run's ``RunParts.starts``) verified and memory-mapped. ``dataset_digest``: the dataset's
    content identity (its ``digest``, :mod:`wam4d.store.dataset_id`), which the run has
    verified."""
    import torch.distributed as dist

    device = device or torch.device("cpu")
    identity = latent_identity(model, info, dataset_digest, spec, hw)
    store = LatentStore(root, identity)
    episodes = sorted(starts)
    rank, world = share()
    todo = store.missing(episodes)
    if world > 1:  # every rank lists what is missing before any rank writes, so the shares agree
        dist.barrier()
    if todo:
        log.info("store.latents: encoding %d of %d episodes into %s", len(todo), len(episodes), store.path)
        store.encode(model, arrays, spec, starts, todo[rank::world], device)
    else:
        log.info("store.latents: every episode's latents are in %s", store.path)
    if world > 1:
        dist.barrier()
    store.open(episodes, dict(enumerate(info.episode_lengths)), starts)
    return store
