"""Everything a training run is made of, built from the train section and the
upstream artifacts' own provenance (dataset metadata, cache provenance).

Checks happen here, before any step: the camera exists, the cache matches the
expected fingerprint, was extracted from this dataset (its content identity),
covers every episode the split needs with data that matches its checksums,
has the camera as a view and a teacher grid that pools onto the WAM grid.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from torch import nn

from wam4d.code_version import version
from wam4d.config import TrainConfig
from wam4d.configtools import ConfigError
from wam4d.envs.simulators import check_state_convention, held_state_advice
from wam4d.errors import Wam4dError
from wam4d.models import BACKBONES
from wam4d.models import text as text_mod
from wam4d.models.blocks import block_names, resolve_block
from wam4d.models.inputs import Stats, model_hw
from wam4d.progress import get_logger
from wam4d.store import dataset_id
from wam4d.store.episodes import DatasetInfo, DatasetSource, inspect_dataset, split_episodes
from wam4d.store.identity import CacheMismatchError
from wam4d.train import parallel
from wam4d.train.align import Aligner, pool_grid, resolve_options
from wam4d.train.data import (
    EpisodeArrays,
    WindowSpec,
    build_windows,
    evenly,
    latent_target_rms,
    load_episodes,
    pixel_mean,
    target_rms,
    window_starts,
)
from wam4d.train.step import Objective, Weights, aligned_block_params

if TYPE_CHECKING:  # the zarr-backed cache is imported only where a cache is opened
    from wam4d.store.cache import FeatureCache

TEXT_DIM = 512
log = get_logger("wam4d.train")


@dataclass
class RunParts:
    """The pieces of a run (see :func:`build_run`)."""

    cfg: TrainConfig
    info: DatasetInfo
    hw: tuple[int, int]
    spec: WindowSpec
    train_eps: list[int]
    val_eps: list[int]
    arrays: EpisodeArrays
    stats: Stats
    train_windows: list[tuple[int, int]]
    val_windows: list[tuple[int, int]]
    model: nn.Module
    objective: Objective
    cache: FeatureCache | None = None
    view: str = ""
    feature: str = ""
    teacher_grid: tuple[int, int] | None = None
    block: str | None = None
    blocks: list[str] = field(default_factory=list)  # the backbone's block names
    # every window start of each episode of the split, whatever the cache's clips (the latents')
    starts: dict[int, np.ndarray] = field(default_factory=dict)
    # the trainable parameters up to the aligned block (the gradient-norm ratio's), or none
    aligned_params: list[nn.Parameter] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)
    # where online mode reads a clip's frames (``clip(ep, view, frame_ids, geometry=)``,
    # ``has_geometry``): the dataset's DatasetSource (the extract stage's decoder)
    source: Any = None
    text: dict[str, np.ndarray] = field(default_factory=dict)  # instruction -> its embedding

    # the per-pixel mean of the training episodes' frames (uint8 at the model size): the
    # trivial video predictor every video score is shown beside (:func:`pixel_mean`)
    mean_frame: np.ndarray | None = None


def check_section(cfg: TrainConfig) -> None:
    if cfg.mode != "baseline" and cfg.future_frames * cfg.frame_stride < cfg.action_chunk:
        raise ConfigError(
            f"train.action_chunk: the alignment window (future_frames {cfg.future_frames} x frame_stride "
            f"{cfg.frame_stride} = {cfg.future_frames * cfg.frame_stride} frames) must span the "
            f"action chunk ({cfg.action_chunk}); raise train.future_frames or train.frame_stride")
    if cfg.latent_loss == "x" and cfg.video_prediction != "x":
        raise ConfigError("train.latent_loss: 'x' needs train.video_prediction: x (a velocity head "
                          "has no clean-target prediction to score)")
    if cfg.image_size % cfg.patch:
        raise ConfigError(f"train.image_size {cfg.image_size} is not a multiple of train.patch {cfg.patch}")


@dataclass(frozen=True)
class TeacherView:
    """What alignment reads of a feature cache: one view's features (name -> width), its token
    grid and the teacher's recorded fingerprint."""

    view: str
    features: dict[str, int]
    grid: tuple[int, int]
    teacher: dict[str, Any] | None = None


@dataclass
class RunData:
    """What a run reads, opened and checked against the config (see :func:`open_data`)."""

    info: DatasetInfo
    source: DatasetSource  # the run's one reader of the dataset
    hw: tuple[int, int]  # the model's input size
    cache: FeatureCache | None
    teacher: TeacherView | None  # the camera's view of the cache
    train_eps: list[int]
    val_eps: list[int]


def open_data(cfg: TrainConfig) -> RunData:
    """The dataset and, but in the baseline, ``train.cache``, opened and checked against the
    config, and the episode split; nothing is hashed or decoded yet (:func:`build_run` verifies
    every byte later). A missing cache, one of another fingerprint, or a dataset whose state is
    not its simulator's fails here."""
    from wam4d.store.cache import FeatureCache

    cache_dir = Path(cfg.cache) if cfg.mode != "baseline" else None
    info = inspect_dataset(cfg.dataset, cfg.camera, cfg.state_key, cfg.action_key, cfg.state_dims)
    source = DatasetSource(info.root, cfg.video_backend)
    train_eps, val_eps = split_episodes(list(range(len(info.episode_lengths))), cfg.val_fraction,
                                        cfg.seed)
    hw = model_hw(info.frame_hw, cfg.image_size, cfg.patch)
    cache = teacher = None
    if cache_dir is not None:
        if not cache_dir.exists():
            raise Wam4dError(f"train.cache: {cfg.cache} does not exist; build it with `wam4d extract` "
                             "or train with --train.mode=baseline")
        try:
            cache = FeatureCache.open(cfg.cache, expect_fingerprint=cfg.cache_fingerprint or None)
        except CacheMismatchError as err:
            raise Wam4dError(f"train.cache_fingerprint {cfg.cache_fingerprint!r} does not match: {err}"
                             ) from None
        teacher = (TeacherView(info.camera, cache.features(info.camera), cache.grid(info.camera),
                               cache.provenance.get("teacher")) if info.camera in cache.views else None)
    check_state_convention(source.collect, info.root, "train.dataset")
    advice = held_state_advice(source.collect, info.state_key, info.state_index, info.state_size,
                               str(info.root))
    if advice:
        log.warning(advice)
    return RunData(info, source, hw, cache, teacher, train_eps, val_eps)


def build_run(cfg: TrainConfig) -> RunParts:
    """Open, check and load everything; no step has run yet. The phases: the inputs opened and
    checked against the config (:func:`open_data`); the model and its alignment built and
    checked; every byte the run reads verified (the dataset hashed: bit rot keeps a file's size
    and modification time, so no shortcut can vouch for it; the cache's source, its episodes
    and, in cached mode, every shard); the episodes decoded."""
    check_section(cfg)
    data = open_data(cfg)
    model = build_model(cfg, data.info, data.hw)
    alignment = build_alignment(cfg, model, data.teacher)
    blocks = block_names(model)
    info, cache = data.info, data.cache
    episodes = data.train_eps + data.val_eps
    start = time.perf_counter()
    records = [Path(cfg.cache) / dataset_id.CACHE_RECORD] if cache is not None else []
    identity = dataset_id.verify(info.root, *records)
    log.info("train.dataset: %d files (%.1f MiB) verified in %.1f s", identity["num_files"],
             identity["bytes"] / 2**20, time.perf_counter() - start)
    if cache is not None:
        dataset_id.check_cache_source(cache.path, info.root, identity)
        cache.check_covers(cfg.cache, info.root, info.episode_lengths, info.camera, episodes)
        if cfg.mode == "cached":  # every shard it reads: under torch.distributed each rank its share
            rank, world = parallel.share()
            cache.verify_shared(episodes, rank, world, parallel.gather)
    arrays = load_episodes(info, episodes, data.hw, source=data.source)
    stats = Stats.compute(arrays, data.train_eps, action_norm=cfg.action_norm)
    text = {t: text_mod.embed_text(t, model.cfg.text_dim)
            for t in sorted(set(arrays.instruction.values()))}
    parts = assemble_run(cfg, info, data.hw, model, alignment, blocks, cache,
                         data.train_eps, data.val_eps, arrays, stats, text)
    parts.source = data.source
    parts.meta["dataset"]["identity"] = dataset_id.summary(identity)  # what --resume checks
    parts.meta["code"] = {"train": version("train")}  # wam4d/code_version.py
    return parts


def build_model(cfg: TrainConfig, info: DatasetInfo, hw: tuple[int, int]) -> nn.Module:
    fields = {"image_h": hw[0], "image_w": hw[1], "patch": cfg.patch,
              "future_frames": cfg.future_frames, "action_dim": info.action_dim,
              "action_chunk": cfg.action_chunk, "state_dim": info.state_dim, "text_dim": TEXT_DIM,
              "attention": cfg.attention, "pos_embed": cfg.pos_embed,
              "video_target": cfg.video_target, "video_prediction": cfg.video_prediction}
    clash = sorted(set(fields) & set(cfg.backbone_args))
    if clash:
        raise ConfigError(f"train.backbone_args: {clash} are set by train.* fields and the data; "
                          "set them there")
    return BACKBONES.get(cfg.backbone)(cfg.preset, **fields, **cfg.backbone_args)


@dataclass
class Alignment:
    """The alignment pieces of a run (all empty without a cache: the baseline)."""

    aligner: Aligner | None = None
    block: str | None = None
    view: str = ""
    feature: str = ""
    teacher_grid: tuple[int, int] | None = None


def build_alignment(cfg: TrainConfig, model: nn.Module, teacher: TeacherView | None) -> Alignment:
    """Aligner (P_h, seeded P_z), captured block, teacher feature and grid of the teacher's view;
    None (the baseline) gives no alignment."""
    if teacher is None:
        return Alignment()
    a = cfg.align
    feature = a.feature or next(iter(teacher.features))
    if feature not in teacher.features:
        raise ConfigError(f"train.align.feature: {feature!r} is not in the cache; it has "
                          f"{', '.join(teacher.features)}")
    exact_static = exact_static_teacher(teacher.teacher)
    pool_grid_check(teacher.grid, model.cfg.grid)
    options = resolve_options(a, exact_static=exact_static)
    aligner = Aligner(model.cfg.width, teacher.features[feature], proj_dim=a.proj_dim,
                      student_hidden=a.student_hidden, teacher_hidden=a.teacher_hidden,
                      projector_seed=a.projector_seed, options=options)
    block = resolve_block(model, a.layer, a.block)
    return Alignment(aligner, block, teacher.view, feature, teacher.grid)


def assemble_run(cfg: TrainConfig, info: DatasetInfo, hw: tuple[int, int], model: nn.Module,
                 alignment: Alignment, blocks: list[str], cache: Any, train_eps: list[int],
                 val_eps: list[int], arrays: EpisodeArrays, stats: Stats,
                 text: dict[str, np.ndarray]) -> RunParts:
    """Windows, video target scale and objective of loaded episodes (``blocks``: the model's
    block names; ``stats``: the training episodes' statistics, ``text``: every instruction's
    embedding).

    ``cache`` is anything with the feature cache's ``frame_ids``/``clip_ids``/
    ``reader`` (and what :func:`run_meta` records); None for the baseline."""
    spec = WindowSpec(cfg.future_frames, cfg.frame_stride, cfg.action_chunk)
    lengths = dict(enumerate(info.episode_lengths))
    train_windows = build_windows(train_eps, lengths, spec, cache)
    val_windows = evenly(build_windows(val_eps, lengths, spec, cache), cfg.val_windows)
    starts = {ep: window_starts(lengths[ep], spec) for ep in train_eps + val_eps}
    if not train_windows:
        raise Wam4dError(f"train.dataset: no training window fits ({spec.span + 1} frames"
                         f"{', within one teacher clip' if cache else ''}); lower train.frame_stride, "
                         "train.future_frames or train.action_chunk")
    # the scale only divides the generated target (no weight depends on it)
    pixels = getattr(model.latent, "spatial_factor", 1) == 1 and getattr(
        model.latent, "temporal_factor", 1) == 1
    scale = cfg.video_scale or (target_rms(arrays, train_windows, spec, cfg.video_target) if pixels
                                else latent_target_rms(model, arrays, train_windows, spec))
    model.cfg = dataclasses.replace(model.cfg, target_scale=float(scale))
    mean = pixel_mean(arrays, train_eps, hw)
    log.info("video target scale %.4f (%s)", scale, "train.video_scale" if cfg.video_scale else
             f"RMS of the training windows' target{'' if pixels else ' in latent space'}")
    a = alignment
    aligned = aligned_block_params(model, a.block, blocks) if a.aligner is not None and a.block else []
    weights = Weights.from_config(cfg)
    objective = Objective(model, a.aligner, a.block, weights, a.teacher_grid)
    parts = RunParts(cfg, info, hw, spec, train_eps, val_eps, arrays, stats, train_windows,
                     val_windows, model, objective, cache, a.view, a.feature, a.teacher_grid, a.block,
                     blocks=blocks, starts=starts, aligned_params=aligned, text=text, mean_frame=mean)
    parts.meta = run_meta(parts)
    return parts


def exact_static_teacher(teacher: dict[str, Any] | None) -> bool:
    """Whether a cache's teacher (its recorded fingerprint) writes exactly constant features
    for static tokens; a teacher that reassigns another cache's features (``shuffled``)
    inherits its source's."""
    from wam4d.extract import TEACHERS
    from wam4d.registry import UnknownNameError

    teacher = teacher or {}
    if "exact_static" in teacher:
        return bool(teacher["exact_static"])
    source = (teacher.get("source") or {}).get("teacher") if isinstance(teacher.get("source"), dict) else None
    if isinstance(source, dict):
        return exact_static_teacher(source)
    try:
        return bool(getattr(TEACHERS.get(str(teacher.get("name", ""))), "exact_static", False))
    except UnknownNameError:
        return False


def pool_grid_check(teacher: tuple[int, int], wam: tuple[int, int]) -> None:
    import torch

    pool_grid(torch.zeros(1, teacher[0] * teacher[1], 1), teacher, wam)


def run_meta(p: RunParts) -> dict[str, Any]:
    """What a checkpoint must say about its data so a policy can be used without the config."""
    info = p.info
    instructions = sorted(set(p.arrays.instruction.values()))
    meta: dict[str, Any] = {
        "dataset": {"root": str(Path(info.root).resolve()), "repo_id": info.repo_id, "fps": info.fps,
                    "camera": info.camera, "frame_hw": list(info.frame_hw), "codec": info.codec,
                    "state_key": info.state_key, "action_key": info.action_key,
                    **({"state_dims": list(info.state_index), "state_size": info.state_size}
                       if info.state_index else {}),
                    "episodes": len(info.episode_lengths)},
        "tasks": list(info.tasks) or instructions,
        "instructions": instructions,
        "split": {"train": p.train_eps, "val": p.val_eps},
        "windows": {"train": len(p.train_windows), "val": len(p.val_windows)},
        "stats": p.stats.to_dict(),
        "model_hw": list(p.hw),
        "text": text_mod.fingerprint(TEXT_DIM),
        "mode": p.cfg.mode,
        **({"state_dropout": p.cfg.state_dropout} if p.cfg.state_dropout else {}),
        "backbone": p.cfg.backbone,
        "model_config": dataclasses.asdict(p.model.cfg),
        "params": sum(x.numel() for x in p.model.parameters()),
    }
    if p.cache is not None:
        aligner = p.objective.aligner
        meta["cache"] = {"path": str(Path(p.cfg.cache).resolve()), "fingerprint": p.cache.fingerprint,
                         "teacher": p.cache.provenance.get("teacher"), "view": p.view,
                         "feature": p.feature, "grid": list(p.teacher_grid), "dtype": p.cache.dtype}
        meta["align"] = {"block": p.block, "p_z_hash": aligner.teacher_hash(),
                         "options": dataclasses.asdict(aligner.options),
                         "extra_params": sum(x.numel() for x in aligner.p_h.parameters())}
    return meta
