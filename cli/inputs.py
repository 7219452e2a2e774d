"""The input paths a command reads, checked right after its configuration is loaded.

A stage imports torch and lerobot before it opens its inputs (seconds, up to a
minute on a busy machine); a mistyped dataset path should not wait for that.
:func:`check_inputs` looks only at the file system: that each configured input
exists and is the kind of thing expected (a dataset root with ``meta/info.json``,
a feature cache with its ``zarr.json``, a run directory or checkpoint file). The
stage still checks the contents (complete dataset layout, cache identity,
checkpoint integrity) when it opens them. :func:`with_extract_weights` gives the
train stage the one input it may take from another section.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from wam4d.config import PipelineConfig
from wam4d.errors import Wam4dError


@dataclass(frozen=True)
class Input:
    """One configured input path: the dotted field, its value, what it must be and how to get one."""

    field: str
    path: str
    kind: str  # "dataset", "cache" or "path"
    fix: str


def _dataset(field: str, path: str) -> Input:
    return Input(field, path, "dataset", f"collect one with `wam4d collect` or set --{field}=PATH "
                 "to the root of a LeRobotDataset v3")


def _cache(field: str, path: str, why: str, other: str) -> Input:
    return Input(field, path, "cache", f"{why}build it with `wam4d extract` (extract.output), set "
                 f"--{field}=PATH to a feature cache, or {other}")


def inputs_of(command: str, cfg: PipelineConfig, args: argparse.Namespace) -> list[Input]:
    """The inputs ``wam4d <command>`` reads with configuration ``cfg`` (``wam4d run`` and the
    commands without a pipeline section read none that exist beforehand)."""
    if command == "extract":
        return [_dataset("extract.dataset", cfg.extract.dataset)]
    if command == "train":
        t = cfg.train
        swept = {s.split("=", 1)[0].removeprefix("train.") for s in getattr(args, "sweep", None) or []}
        out = [] if "dataset" in swept else [_dataset("train.dataset", t.dataset)]
        if t.mode != "baseline" and t.trainer != "lerobot" and not swept & {"cache", "mode"}:
            out.append(_cache("train.cache", t.cache, f"train.mode={t.mode} reads its alignment "
                              "targets there: ", "train without alignment (--train.mode=baseline)"))
        return out
    if command == "eval":
        e = cfg.eval
        out = []
        if e.policy == "checkpoint":
            out.append(Input("eval.checkpoint", e.checkpoint, "path",
                             "train one with `wam4d train` or set --eval.checkpoint=PATH to a run "
                             "directory or checkpoint file (or --eval.policy=expert for the "
                             "scripted expert)"))
        elif e.policy == "lerobot":
            out.append(Input("eval.checkpoint", e.checkpoint, "path",
                             "set --eval.checkpoint=PATH to a LeRobot pretrained-policy folder "
                             "(lerobot-train writes <output_dir>/checkpoints/<step>/pretrained_model)"))
        if e.dataset:
            out.append(_dataset("eval.dataset", e.dataset))
        if e.cache:
            out.append(_cache("eval.cache", e.cache, "", "leave eval.cache empty for the "
                              "checkpoint's cache"))
        return out
    if command == "bench":
        return [Input("bench.train_run", cfg.bench.train_run, "path",
                      "train a run with `wam4d train` or set --bench.train_run=PATH to its "
                      "run directory (train.output)")]
    return []


def problem(item: Input) -> str | None:
    """What is wrong with ``item`` on disk, or None."""
    path = Path(item.path)
    if not path.exists():
        return f"{item.path} does not exist"
    if item.kind == "dataset" and not (path / "meta" / "info.json").is_file():
        return f"{item.path} is not a LeRobot dataset (no meta/info.json)"
    if item.kind == "cache" and not (path / "zarr.json").is_file():
        return f"{item.path} is not a feature cache (no zarr.json)"
    return None


def check_inputs(command: str, cfg: Any, args: argparse.Namespace) -> None:
    """Raise a :class:`Wam4dError` naming the field, the path and the fix for the first input
    of ``wam4d <command>`` that is missing (no stage is imported)."""
    if not isinstance(cfg, PipelineConfig):
        return
    for item in inputs_of(command, cfg, args):
        why = problem(item)
        if why is not None:
            raise Wam4dError(f"{item.field}: {why}; {item.fix}")


def with_extract_weights(cfg: PipelineConfig) -> PipelineConfig:
    """``cfg`` with an empty ``train.teacher_weights`` set to ``extract.teacher_args.weights`` when
    the extract section describes the training cache (``extract.output`` is ``train.cache``): a
    weights file that moved is then given once, where the teacher is configured."""
    weights = cfg.extract.teacher_args.get("weights")
    same = Path(cfg.extract.output).absolute() == Path(cfg.train.cache).absolute()
    if cfg.train.teacher_weights or not weights or not isinstance(weights, str) or not same:
        return cfg
    return replace(cfg, train=replace(cfg.train, teacher_weights=weights))
