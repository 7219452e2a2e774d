"""Atomic, self-describing training checkpoints (loaded with ``weights_only=True``).

``<run>/checkpoints/step_XXXXXXX.pt`` holds the model, its EMA copy, the
aligner (P_h and the frozen P_z), optimiser, scheduler, RNG states, the step,
the resolved config and the run metadata (dataset facts, normalisation
statistics, cache fingerprint, P_z hash). Files are written under a temporary
name, fsynced and renamed; the file's SHA-256 goes beside it
(``step_XXXXXXX.pt.sha256``) and is checked on every load, so a damaged file is
refused instead of being trained or evaluated on; ``checkpoints/latest.json``
then points at the newest one. Only the last ``keep`` are kept. A checkpoint of
``format`` 2 or later was written with its ``.sha256``: without it, it is
refused (only older ones load unverified, with a warning).

A run with ``train.parallel: fsdp`` also writes ``step_XXXXXXX.dcp/``, its
sharded state (model, aligner, optimiser, EMA) in ``torch.distributed.checkpoint``
files written by every rank; the ``.pt`` beside it is then the consolidated
weights and everything else (no optimiser) and records the SHA-256 of every
file of the directory, which is checked before resuming. The directory is
written under ``.partial`` and renamed before the ``.pt`` is written, so a
``.pt`` always has a complete directory beside it.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import re
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wam4d.errors import Wam4dError
from wam4d.progress import get_logger

log = get_logger("wam4d.train")

CKPT_DIR = "checkpoints"
LATEST = "latest.json"
HASH_SUFFIX = ".sha256"
FORMAT = 2  # of the checkpoint's contents (``state["format"]``)
SHA256_FORMAT = 2  # from this format on a checkpoint is always written with its .sha256
SHARDED_SUFFIX = ".dcp"
_NAME = re.compile(r"step_(\d{7,})\.pt$")


def rng_state() -> dict[str, Any]:
    """Python, numpy and torch RNG states in a form ``weights_only`` loading accepts."""
    np_state = np.random.get_state()
    py_state = random.getstate()
    return {"torch": torch.get_rng_state(),
            "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), int(np_state[2]),
                      int(np_state[3]), float(np_state[4])],
            "python": [py_state[0], list(py_state[1]), py_state[2]],
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n[0], n[1].numpy().astype(np.uint32), n[2], n[3], n[4]))
    p = state["python"]
    random.setstate((p[0], tuple(p[1]), p[2]))
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def checkpoint_path(run_dir: str | Path, step: int) -> Path:
    return Path(run_dir) / CKPT_DIR / f"step_{step:07d}.pt"


def list_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    d = Path(run_dir) / CKPT_DIR
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := _NAME.search(p.name))]
    return sorted(found)


def save_checkpoint(run_dir: str | Path, step: int, state: dict[str, Any], keep: int) -> Path:
    """Write ``state`` atomically as the checkpoint of ``step``; prune to the last ``keep``."""
    path = checkpoint_path(run_dir, step)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "wb") as fh:
        torch.save(state, fh)
        fh.flush()
        os.fsync(fh.fileno())
    digest = file_sha256(tmp)
    os.replace(tmp, path)
    _write_text_atomic(hash_path(path), f"{digest}  {path.name}\n")
    _write_text_atomic(path.parent / LATEST, json.dumps({"step": step, "file": path.name}, indent=2))
    for _, old in list_checkpoints(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
        hash_path(old).unlink(missing_ok=True)
        shutil.rmtree(sharded_path(old), ignore_errors=True)
    return path


def sharded_path(path: Path) -> Path:
    """The sharded-state directory of checkpoint ``path`` (``step_XXXXXXX.dcp``)."""
    return path.with_suffix(SHARDED_SUFFIX)


def _file_hashes(folder: Path, names: list[str]) -> dict[str, str]:
    """SHA-256 of this rank's share of ``names`` (every rank hashes ``world``-th of the files),
    gathered on every rank."""
    import torch.distributed as dist

    rank, world = dist.get_rank(), dist.get_world_size()
    mine = {n: file_sha256(folder / n) if (folder / n).is_file() else "" for n in names[rank::world]}
    parts: list[Any] = [None] * world
    dist.all_gather_object(parts, mine)
    return {k: v for part in parts for k, v in part.items()}


def save_sharded(run_dir: str | Path, step: int, state: dict[str, Any]) -> dict[str, str]:
    """Every rank: write ``state`` (DTensors and replicated tensors) as the sharded state of
    ``step`` with DCP; returns the SHA-256 of each file written. The directory must be on a
    filesystem every rank sees."""
    import torch.distributed as dist
    import torch.distributed.checkpoint as dcp

    final = sharded_path(checkpoint_path(run_dir, step))
    tmp = final.with_name(final.name + ".partial")
    if dist.get_rank() == 0:
        shutil.rmtree(tmp, ignore_errors=True)  # left by a run killed while writing it
        tmp.mkdir(parents=True)
    dist.barrier()
    with warnings.catch_warnings():  # DCP's own use of a deprecated storage call
        warnings.filterwarnings("ignore", message="TypedStorage is deprecated")
        dcp.save(state, checkpoint_id=str(tmp))
    dist.barrier()
    hashes = _file_hashes(tmp, sorted(p.name for p in tmp.iterdir()))
    if dist.get_rank() == 0:
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
    dist.barrier()
    return hashes


def load_sharded(path: Path, recorded: dict[str, str], state: dict[str, Any]) -> None:
    """Every rank: check the files of checkpoint ``path``'s sharded state against the SHA-256
    it recorded, then load them into ``state`` in place (DCP reshards to this run's ranks)."""
    import torch.distributed.checkpoint as dcp

    folder = sharded_path(path)
    got = _file_hashes(folder, sorted(recorded))
    bad = sorted(n for n, digest in recorded.items() if got.get(n) != digest)
    if bad:
        what = ", ".join(f"{n} ({'missing' if not got.get(n) else 'changed'})" for n in bad[:4])
        raise Wam4dError(f"{folder}: sharded checkpoint is corrupt: {what} differ from the SHA-256 "
                         f"{path.name} recorded when it was written; delete {path.name}, its "
                         f"{hash_path(path).name} and {folder.name} to fall back to the previous "
                         "checkpoint, or retrain")
    dcp.load(state, checkpoint_id=str(folder))


def hash_path(path: Path) -> Path:
    """Where the SHA-256 of checkpoint ``path`` is kept (``sha256sum`` format)."""
    return path.with_name(path.name + HASH_SUFFIX)


def file_sha256(path: Path) -> str:
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def verify_checkpoint(path: Path) -> str:
    """Refuse a checkpoint whose bytes differ from the SHA-256 recorded beside it; return the
    SHA-256 of its bytes (what names the model in results: a path and step can be retrained)."""
    recorded = hash_path(path)
    got = file_sha256(path)
    if not recorded.exists():
        return got  # load_verified decides from the checkpoint's format
    want = recorded.read_text().split()[:1]
    if want != [got]:
        raise Wam4dError(f"{path}: checkpoint is corrupt: its SHA-256 {got[:16]}... differs from "
                         f"the one recorded in {recorded.name} when it was written "
                         f"({(want or ['nothing'])[0][:16]}...); delete both files to fall back to "
                         "the previous checkpoint, or retrain")
    return got


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The newest complete checkpoint of a run (``latest.json``, else the highest step)."""
    d = Path(run_dir) / CKPT_DIR
    pointer = d / LATEST
    if pointer.exists():
        try:
            p = d / json.loads(pointer.read_text())["file"]
            if p.exists():
                return p
        except (ValueError, KeyError):
            pass
    found = list_checkpoints(run_dir)
    return found[-1][1] if found else None


def resolve(path: str | Path) -> Path:
    """A checkpoint file from a run directory or a file path (clear error otherwise)."""
    path = Path(path)
    if path.is_dir():
        ckpt = latest_checkpoint(path)
        if ckpt is None:
            raise Wam4dError(f"{path}: no checkpoint in {path / CKPT_DIR}; train first with "
                             "`wam4d train` or point to a step_*.pt file")
        return ckpt
    if not path.exists():
        raise Wam4dError(f"{path}: checkpoint not found")
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu",
                    mmap: bool = False) -> dict[str, Any]:
    """A verified checkpoint's contents (``mmap``: tensors read from the file when used)."""
    return load_verified(path, map_location, mmap)[0]


def load_verified(path: str | Path, map_location: str | torch.device = "cpu",
                  mmap: bool = False) -> tuple[dict[str, Any], str]:
    """A verified checkpoint's contents and the SHA-256 of the bytes they were read from."""
    path = resolve(path)
    sha256 = verify_checkpoint(path)
    try:
        state = torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except Exception as err:  # a truncated or foreign file
        raise Wam4dError(f"{path}: cannot read the checkpoint ({type(err).__name__}: {err}); "
                         "delete it to fall back to the previous one") from None
    if not hash_path(path).exists():
        fmt = state.get("format", 0) if isinstance(state, dict) else 0
        if isinstance(fmt, int) and fmt >= SHA256_FORMAT:
            raise Wam4dError(f"{path}: its {hash_path(path).name} is missing, so its bytes cannot be "
                             "verified (this checkpoint was written with one); restore that file, "
                             "or delete the checkpoint to fall back to the previous one")
        log.warning("%s: no %s beside it (written before checkpoints carried a checksum); "
                    "loaded unverified", path, hash_path(path).name)
    return state, sha256


def trim_metrics(path: Path, step: int) -> None:
    """On resume keep the lines of ``metrics.jsonl`` up to ``step`` (later ones are redone).

    A torn last line (the run was killed while writing it) is dropped with a
    warning; an unreadable line elsewhere is an error naming it.
    """
    if not path.exists():
        return
    lines = [(i + 1, ln) for i, ln in enumerate(path.read_text(errors="replace").splitlines()) if ln.strip()]
    keep = []
    for lineno, line in lines:
        try:
            record_step = int(json.loads(line)["step"])
        except (ValueError, KeyError, TypeError) as err:
            if lineno == lines[-1][0]:
                log.warning("%s: dropped its torn last line %d (%r): the run was stopped while "
                            "writing it", path, lineno, line[:60])
                continue
            raise Wam4dError(f"{path}: line {lineno} is not a metrics record ({type(err).__name__}: "
                             f"{err}); delete that line, then resume") from None
        if record_step <= step:
            keep.append(line)
    _write_text_atomic(path, "".join(ln + "\n" for ln in keep))
