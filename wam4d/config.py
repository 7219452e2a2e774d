"""The pipeline configuration: one typed, frozen section per stage.

``pipeline.yaml`` at the repository root is parsed into :class:`PipelineConfig`.
Each stage receives only its own section; what a stage needs from an upstream
stage (dataset layout, teacher, cache fingerprint, checkpoint config) it reads
from that artifact's recorded provenance, never from another section.
Paths in a section are relative to the working directory unless absolute.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml

from wam4d.configtools import ConfigError, apply_override, build, field, to_dict

DEFAULT_TASKS = ("reach-v3", "button-press-v3", "drawer-open-v3", "push-v3")


@dataclass(frozen=True)
class CollectConfig:
    """Stage 0: scripted Meta-World demonstrations written as a LeRobotDataset."""

    output: str = field("runs/default/dataset", doc="dataset root directory")
    repo_id: str = field("wam4d/metaworld", doc="LeRobot repo id recorded in the dataset")
    tasks: tuple[str, ...] = field(list(DEFAULT_TASKS), doc="Meta-World v3 task names")
    episodes_per_task: int = field(40, min=1, doc="successful demonstrations kept per task")
    seed: int = field(0, min=0, doc="base seed; slot k, attempt a of a task uses seed + a * episodes_per_task + k")
    max_attempts_per_episode: int = field(3, min=1, doc="attempts before a task is reported short")
    horizon: int = field(200, min=1, max=500, doc="env steps per episode at most")
    image_size: int = field(128, min=16, max=1024, doc="rendered square image side (px)")
    cameras: tuple[str, ...] = field(["corner3"], doc="Meta-World camera names")
    codec: Literal["libsvtav1", "h264", "hevc", "png"] = field(
        "h264", doc="video codec; 'png' stores lossless frames (no train/test codec gap)")
    sidecar: bool = field(True, doc="write the geometry sidecar (depth, segmentation, poses)")
    workers: int = field(0, min=0, doc="parallel worker processes; 0 = one per core")


@dataclass(frozen=True)
class StoreConfig:
    """Feature cache layout choices (the writer is the extract stage)."""

    dtype: Literal["float16", "bfloat16", "float32"] = field("float16", doc="on-disk feature dtype")
    chunk_mib: float = field(1.0, min=0.05, max=64.0, doc="target inner-chunk size (MiB)")


@dataclass(frozen=True)
class ExtractConfig:
    """Stage 1: run a frozen teacher over the dataset into the feature cache."""

    dataset: str = field("runs/default/dataset", doc="LeRobotDataset root to read")
    output: str = field("runs/default/cache", doc="feature cache (zarr group) to write")
    teacher: str = field("geometric", doc="teacher name (see `wam4d extract --list-teachers`)")
    teacher_args: dict[str, Any] = field({}, doc="teacher-specific options, validated by the teacher")
    cameras: tuple[str, ...] = field([], doc="camera keys to extract; empty = every camera")
    clip_frames: int = field(32, min=2, doc="frames per teacher clip (features depend on the clip)")
    frame_stride: int = field(1, min=1, doc="take every k-th dataset frame")
    video_backend: Literal["pyav", "torchcodec"] = field("pyav", doc="lerobot video decoder")


@dataclass(frozen=True)
class AlignConfig:
    """4D-WAM alignment: which block, projectors and the two losses."""

    layer: int = field(-1, min=-1, doc="0-based block index; -1 = floor(2/3 * depth)")
    proj_dim: int = field(256, min=1, doc="shared projection dim d")
    student_hidden: int = field(256, min=1, doc="P_h hidden width")
    teacher_hidden: int = field(256, min=1, doc="P_z hidden width (frozen, seeded)")
    projector_seed: int = field(1234, doc="seed of the frozen teacher projector P_z")
    variant: Literal["paper", "official_fastwam", "official_lingbot"] = field(
        "paper", doc="loss form: the paper's equations or an official-release variant")
    tau_sim: float = field(0.1, min=1e-4, doc="destination similarity temperature")
    lambda_motion: float = field(0.005, min=0.0, doc="weight of L_motion")
    lambda_dest: float = field(0.01, min=0.0, doc="weight of L_dest")


@dataclass(frozen=True)
class TrainConfig:
    """Stage 2: train the world action model (baseline, cached or online)."""

    dataset: str = field("runs/default/dataset", doc="LeRobotDataset root")
    cache: str = field("runs/default/cache", doc="feature cache (cached/online modes)")
    output: str = field("runs/default/train", doc="run directory (checkpoints, logs)")
    mode: Literal["baseline", "cached", "online"] = field("cached", doc="alignment target source")
    backbone: str = field("wam_dit", doc="backbone name")
    preset: str = field("default", doc="backbone size preset")
    camera: str = field("", doc="camera key; empty = the dataset's first camera")
    image_size: int = field(64, min=8, doc="model input side (px)")
    future_frames: int = field(2, min=1, doc="predicted future video frames")
    frame_stride: int = field(4, min=1, doc="dataset frames between video frames")
    action_chunk: int = field(8, min=1, doc="actions predicted per chunk")
    steps: int = field(2000, min=1, doc="optimisation steps")
    batch_size: int = field(64, min=1, doc="per-process batch size")
    grad_accum: int = field(1, min=1, doc="micro-batches per optimiser step")
    lr: float = field(3e-4, min=0.0, doc="peak learning rate")
    weight_decay: float = field(1e-2, min=0.0)
    betas: tuple[float, float] = field([0.9, 0.95])
    warmup_frac: float = field(0.05, min=0.0, max=1.0)
    min_lr_frac: float = field(0.01, min=0.0, max=1.0)
    grad_clip: float = field(1.0, min=0.0)
    ema: float = field(0.999, min=0.0, max=1.0, doc="EMA decay; 0 disables")
    precision: Literal["auto", "fp32", "bf16"] = field("auto", doc="auto = bf16 on GPU, fp32 on CPU")
    seed: int = field(0)
    val_fraction: float = field(0.1, min=0.0, max=0.9)
    num_workers: int = field(2, min=0)
    log_every: int = field(20, min=1)
    ckpt_every: int = field(500, min=1)
    keep_last: int = field(2, min=1)
    align: AlignConfig = field(AlignConfig())


@dataclass(frozen=True)
class EvalConfig:
    """Stage 3: closed-loop rollouts, perturbations and analyses."""

    checkpoint: str = field("runs/default/train", doc="run directory or checkpoint file")
    output: str = field("runs/default/eval", doc="evaluation output directory")
    tasks: tuple[str, ...] = field([], doc="tasks to evaluate; empty = the checkpoint's tasks")
    episodes_per_task: int = field(20, min=1)
    seed: int = field(100000, min=0, doc="first evaluation seed (disjoint from demo seeds)")
    horizon: int = field(200, min=1)
    execute_steps: int = field(4, min=1, doc="actions executed per predicted chunk")
    flow_steps: int = field(10, min=1, doc="denoising steps per chunk")
    perturbations: tuple[str, ...] = field([], doc="perturbation suite; empty = clean only")
    level: int = field(2, min=1, max=5, doc="perturbation level")
    videos_per_condition: int = field(2, min=0)
    workers: int = field(0, min=0, doc="0 = one per core")


@dataclass(frozen=True)
class BenchConfig:
    """The cached-vs-online training cost benchmark."""

    output: str = field("runs/default/bench")
    warmup_steps: int = field(3, min=0)
    block_steps: int = field(5, min=1)
    blocks: int = field(3, min=1)
    modes: tuple[str, ...] = field(["baseline", "cached", "online"], choices=["baseline", "cached", "online"])


@dataclass(frozen=True)
class RunConfig:
    """The end-to-end job `wam4d run`."""

    root: str = field("runs/default", doc="where every stage writes")
    profile: Literal["quick", "paper", "tiny"] = field("quick")


@dataclass(frozen=True)
class PipelineConfig:
    collect: CollectConfig = field(CollectConfig())
    store: StoreConfig = field(StoreConfig())
    extract: ExtractConfig = field(ExtractConfig())
    train: TrainConfig = field(TrainConfig())
    eval: EvalConfig = field(EvalConfig())
    bench: BenchConfig = field(BenchConfig())
    run: RunConfig = field(RunConfig())


def parse_override(text: str) -> tuple[str, Any]:
    """``"train.steps=100"`` -> ``("train.steps", 100)`` (value parsed as YAML)."""
    key, sep, value = text.removeprefix("--").partition("=")
    if not sep or not key:
        raise ConfigError(f"override {text!r}: expected --section.key=value")
    return key, yaml.safe_load(value) if value != "" else ""


def load_pipeline(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> PipelineConfig:
    """Read ``pipeline.yaml`` (or defaults when ``path`` is None) and apply overrides."""
    raw: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        if not path.exists():
            raise ConfigError(f"{path}: config file not found")
        loaded = yaml.safe_load(path.read_text()) or {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"{path}: expected a mapping of sections at the top level")
        raw = loaded
    for text in overrides:
        key, value = parse_override(text)
        apply_override(raw, key, value)
    return build(PipelineConfig, raw, str(path) if path else "pipeline")


def section_dict(section: Any) -> dict[str, Any]:
    return to_dict(section)


__all__ = [
    "AlignConfig", "BenchConfig", "CollectConfig", "ConfigError", "EvalConfig", "ExtractConfig",
    "PipelineConfig", "RunConfig", "StoreConfig", "TrainConfig", "build", "load_pipeline",
    "parse_override", "section_dict", "to_dict",
]
