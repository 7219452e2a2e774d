"""``--resume``: a run's newest checkpoint, loaded and checked against the run that would
continue it, every check in one place.

Refused: a setting that defines the result changed (declared on ``TrainConfig``;
the others may change), another feature cache, another train code version,
another dataset (its content identity) or another video target scale. A
different thread count is only a warning: the continuation then matches an
uninterrupted run to rounding, not bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from wam4d.code_version import version
from wam4d.config import TrainConfig
from wam4d.errors import Wam4dError
from wam4d.fingerprint import resumable_fields, unless_default_values
from wam4d.models import checkpoint as ck
from wam4d.progress import get_logger

if TYPE_CHECKING:
    from wam4d.train.parallel import Sharded

log = get_logger("wam4d.train")

# Fields that may change between a run and its resumption (declared on TrainConfig).
RESUMABLE = resumable_fields(TrainConfig)
# What a run recorded before a field existed did (read as such on --resume).
LEGACY_CONFIG = {"parallel": "ddp"}


# What a checkpoint's train section reads for a key it predates (see :func:`recorded_config`).
PREDATED = {**LEGACY_CONFIG, **unless_default_values(TrainConfig)}


def recorded_config(saved: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's train section with the keys it predates filled in as what it did: the
    legacy values, and the defaults of fields added as ``"unless-default"``."""
    return {**PREDATED, **saved}


@dataclass(frozen=True)
class ThisRun:
    """What the continuing run records, held against what its checkpoint recorded."""

    config: dict[str, Any]  # its train section (configtools.to_dict)
    meta: dict[str, Any]  # its run metadata (RunParts.meta)
    target_scale: float  # the video target scale its training windows give
    threads: int  # torch threads per process
    dataset: str  # train.dataset (named in the messages)


def load_resumable(run_dir: str | Path, now: ThisRun, map_location: str | torch.device = "cpu",
                   mmap: bool = False) -> tuple[Path, dict[str, Any]] | None:
    """The newest checkpoint of ``run_dir`` and its state (None: it has none), refused with the
    fix when it cannot continue as ``now``."""
    path = ck.latest_checkpoint(run_dir)
    if path is None:
        return None
    state = ck.load_checkpoint(path, map_location=map_location, mmap=mmap)
    saved, meta = {**PREDATED, **state["config"]}, state["meta"]  # as recorded_config
    diffs = [k for k in now.config if k not in RESUMABLE and saved.get(k) != now.config[k]]
    if diffs:
        raise Wam4dError(f"--resume: {path} was trained with different "
                         + "; ".join(f"train.{k}: {saved.get(k)!r} -> {now.config[k]!r}" for k in diffs)
                         + "; use the same settings or start another run (--overwrite)")
    old_fp = (meta.get("cache") or {}).get("fingerprint")
    new_fp = (now.meta.get("cache") or {}).get("fingerprint")
    if old_fp != new_fp:
        raise Wam4dError(f"--resume: {path} was trained on cache {old_fp}, train.cache now has "
                         f"{new_fp}; resume with the original cache")
    had_code = (meta.get("code") or {}).get("train", 1)  # 1: before versions existed
    if had_code != version("train"):
        raise Wam4dError(f"--resume: {path} was trained by train code version {had_code}, this "
                         f"wam4d has version {version('train')} (wam4d/code_version.py): the run "
                         "would mix two trainers; start another run (--overwrite), or resume with "
                         "the wam4d that began it")
    was, ident = (meta.get("dataset") or {}).get("identity"), now.meta["dataset"].get("identity")
    if was is None:
        log.warning("--resume: %s recorded no dataset identity (written before checkpoints "
                    "did): it cannot be checked that train.dataset is the data it was trained "
                    "on", path)
    elif ident is not None and was.get("digest") != ident.get("digest"):
        raise Wam4dError(
            f"--resume: {path} was trained on a dataset with identity {was.get('digest')} "
            f"({was.get('num_files')} files), train.dataset {now.dataset} now has "
            f"{ident.get('digest')} ({ident.get('num_files')} files): re-collected or changed "
            "since; resume on the data it was trained on, or start another run (--overwrite)")
    had, scale = (meta.get("model_config") or {}).get("target_scale", 1.0), now.target_scale
    if abs(had - scale) > 1e-9 * max(1.0, abs(had)):
        raise Wam4dError(f"--resume: {path} was trained with video target scale {had:.6g}, the "
                         f"training windows now give {scale:.6g} (train.dataset changed?); resume on "
                         "the data it was trained on, or start another run (--overwrite)")
    had_threads = state.get("threads")
    if had_threads is not None and had_threads != now.threads:
        log.warning("--resume: %s was trained on %d thread(s) per process, this run has %d: on "
                    "some CPUs the float32 sums then round differently, so the continuation "
                    "matches an uninterrupted run only to rounding, not bit for bit; pass "
                    "--train.threads=%d to keep it bitwise", path, had_threads, now.threads,
                    had_threads)
    return path, state


def restore(run_dir: str | Path, now: ThisRun, model: nn.Module, ema: nn.Module | None,
            aligner: Any, opt: torch.optim.Optimizer,
            sched: torch.optim.lr_scheduler.LRScheduler, sharded: Sharded | None,
            device: torch.device) -> int:
    """Continue from the newest checkpoint of ``run_dir``, checked (:func:`load_resumable`):
    weights, EMA, aligner and optimiser (from the shards under fsdp, ``sharded``), scheduler and
    RNG; the step it was written at (0 when the run has no checkpoint)."""
    # fsdp reads its weights from the shards (DCP loads them into this rank's own state): the
    # consolidated ones stay in the file
    template = sharded.state_template(opt) if sharded is not None else None
    found = load_resumable(run_dir, now, map_location="cpu" if sharded else device,
                           mmap=sharded is not None)
    if found is None:
        return 0
    path, state = found
    if sharded is not None:
        info = state.get("sharded")
        if not info:
            raise Wam4dError(f"--resume: {path} holds no sharded state (it was not written with "
                             "train.parallel: fsdp); resume with the run's own train.parallel")
        from torch.distributed.checkpoint.state_dict import set_state_dict

        ck.load_sharded(path, info["sha256"], template)
        set_state_dict(sharded.net, opt, model_state_dict=template["model"],
                       optim_state_dict=template["optim"])
    else:
        model.load_state_dict(state["model"])
        if ema is not None:
            ema.load_state_dict(state["ema"])
        if aligner is not None:
            aligner.load_state_dict(state["aligner"])
        opt.load_state_dict(state["optimizer"])
    if aligner is not None:
        want = state["meta"]["align"]["p_z_hash"]
        if aligner.teacher_hash() != want:
            raise Wam4dError(f"--resume: restored P_z hash differs from {want}")
    sched.load_state_dict(state["scheduler"])
    ck.set_rng_state(state["rng"])
    step = int(state["step"])
    log.info("resumed %s at step %d", path, step)
    return step
