"""``wam4d run``: every stage in order on one pipeline.yaml, skipping finished ones.

collect -> extract -> train (cached) -> eval (clean + perturbation suite) ->
bench cost -> report. All outputs go under ``run.root``; each stage's paths
are set from it so the stages always chain. A *profile* (``run.profile``)
sets sizes for the budget at hand, but only for fields the configuration
leaves at their defaults: anything set in pipeline.yaml or on the command
line wins.

A stage counts as finished when ``<root>/run_state.json`` holds its
fingerprint (a hash of its resolved section and of the fingerprints of the
stages before it) marked done. A stage that was started with the same
fingerprint but not finished (the run was interrupted) is resumed, keeping
what it had written. A stage whose fingerprint changed has its old output
deleted first (only folders that wam4d marked as that stage's output; see
:mod:`wam4d.outputs`) and runs afresh, and so does every later one; ``--from
STAGE`` does the same by hand.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from wam4d.config import PipelineConfig
from wam4d.configtools import to_dict
from wam4d.progress import get_logger
from wam4d.provenance import write_json_atomic, write_resolved_config

log = get_logger("wam4d.run")

STAGES = ("collect", "extract", "train", "eval", "bench", "report")

# Sizes per profile, applied to fields left at their defaults. "quick" is the
# README's main job (15 minutes on a 2-core CPU); "tiny" is for tests (seconds
# per stage); "paper" uses the full counts and levels (hours; never in CI).
PROFILES: dict[str, dict[str, dict[str, Any]]] = {
    "tiny": {
        "collect": {"tasks": ["reach-v3"], "episodes_per_task": 2, "horizon": 100, "image_size": 64},
        "extract": {"clip_frames": 16},
        "run": {"extract_ranks": 1},
        "train": {"steps": 6, "batch_size": 4, "num_workers": 0, "log_every": 2, "ckpt_every": 3,
                  "val_every": 3, "val_windows": 8, "preset": "tiny", "image_size": 32,
                  "frame_stride": 2, "action_chunk": 4, "ema": 0.9, "val_fraction": 0.5},
        "eval": {"episodes_per_task": 1, "horizon": 20, "videos_per_condition": 1, "workers": 1},
        "bench": {"warmup_steps": 1, "block_steps": 2, "blocks": 1, "memory_steps": 1},
    },
    "quick": {
        "collect": {"episodes_per_task": 20},
        "train": {"steps": 400, "batch_size": 32},
        "eval": {"episodes_per_task": 5, "videos_per_condition": 1},
        "bench": {"warmup_steps": 2, "block_steps": 4, "blocks": 2, "memory_steps": 2},
    },
    "paper": {
        "collect": {"episodes_per_task": 100},
        "train": {"steps": 30000},
        "eval": {"episodes_per_task": 50, "videos_per_condition": 2},
        "bench": {"warmup_steps": 5, "block_steps": 10, "blocks": 5},
    },
}


def _with_defaults_replaced(section: Any, values: dict[str, Any]) -> Any:
    """``section`` with ``values`` applied to the fields that still hold their defaults."""
    default = type(section)()
    changes = {}
    for name, value in values.items():
        current = getattr(section, name)
        if current == getattr(default, name):
            field_type = type(current)
            changes[name] = tuple(value) if field_type is tuple else value
    return dataclasses.replace(section, **changes) if changes else section


def resolve(cfg: PipelineConfig) -> PipelineConfig:
    """Apply the profile and chain every stage's paths under ``run.root``."""
    root = Path(cfg.run.root)
    sections = {name: getattr(cfg, name) for name in ("collect", "extract", "train", "eval", "bench", "run")}
    for name, values in PROFILES[cfg.run.profile].items():
        sections[name] = _with_defaults_replaced(sections[name], values)
    dataset, cache, train = str(root / "dataset"), str(root / "cache"), str(root / "train")
    sections["collect"] = dataclasses.replace(sections["collect"], output=dataset)
    sections["extract"] = dataclasses.replace(sections["extract"], dataset=dataset, output=cache)
    sections["train"] = dataclasses.replace(sections["train"], dataset=dataset, cache=cache, output=train,
                                            mode="cached")
    sections["eval"] = dataclasses.replace(sections["eval"], checkpoint=train, output=str(root / "eval"))
    sections["bench"] = dataclasses.replace(sections["bench"], train_run=train, output=str(root / "bench"))
    return dataclasses.replace(cfg, **sections)


def fingerprint(section: Any, upstream: str) -> str:
    blob = json.dumps({"section": to_dict(section), "upstream": upstream}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _namespace(**kwargs: Any) -> argparse.Namespace:
    base = {"resume": False, "overwrite": False, "action": None, "list_tasks": False,
            "list_teachers": False, "list_perturbations": False}
    base.update(kwargs)
    return argparse.Namespace(**base)


def extract_stage(cfg: PipelineConfig, resume: bool) -> int:
    """Extraction, over one torchrun rank per core (``run.extract_ranks``) when that is > 1."""
    from wam4d.cli import _handler

    ranks = cfg.run.extract_ranks or os.cpu_count() or 1
    if ranks <= 1:
        return _handler("wam4d.extract.job:cli_extract")(cfg.extract, cfg.store, _namespace(resume=resume))
    spec = Path(cfg.run.root) / "extract_pipeline.yaml"
    spec.write_text(yaml.safe_dump({"extract": to_dict(cfg.extract), "store": to_dict(cfg.store)}))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ranks}",
           "-m", "wam4d.cli", "extract", "--config", str(spec), *(["--resume"] if resume else [])]
    return subprocess.run(cmd, check=False, env={**os.environ, "OMP_NUM_THREADS": "1"}).returncode


@dataclasses.dataclass
class Stage:
    """One stage of the run: what fingerprints it, how it runs, how its old output goes."""

    section: Any
    run: Callable[[bool], int]  # (resume) -> exit code
    clear: Callable[[], None] = lambda: None  # delete the output of an outdated run


def _stages(cfg: PipelineConfig) -> dict[str, Stage]:
    from wam4d.cli import _handler
    from wam4d.outputs import remove_output

    def call(target: str, section: Any, **kw: Any) -> Callable[[bool], int]:
        return lambda resume: _handler(target)(section, _namespace(resume=resume, **kw))

    def report(_resume: bool) -> int:
        from wam4d.report import write_report

        path = write_report(cfg)
        print(f"report: {path.resolve()}")
        return 0

    def clear_collect() -> None:
        from wam4d.eval.collect import remove_outputs

        remove_outputs(cfg.collect)

    def clear_eval() -> None:
        from wam4d.eval.runner import model_name

        remove_output(Path(cfg.eval.output) / "suite" / model_name(cfg.eval), "eval", [cfg.eval.checkpoint])

    def run_eval(resume: bool) -> int:
        return (call("wam4d.eval.cli:cli_eval", cfg.eval, analysis="suite")(resume)
                or call("wam4d.eval.cli:cli_eval", cfg.eval, analysis="viz-perturbations")(resume))

    bench = call("wam4d.train.cost:cli_bench", cfg.bench, what="cost", overwrite=True)
    return {
        "collect": Stage(cfg.collect, call("wam4d.eval.collect:cli_collect", cfg.collect), clear_collect),
        "extract": Stage((cfg.extract, cfg.store), lambda resume: extract_stage(cfg, resume),
                         lambda: remove_output(cfg.extract.output, "extract", [cfg.extract.dataset])),
        "train": Stage(cfg.train, call("wam4d.train.trainer:cli_train", cfg.train),
                       lambda: remove_output(cfg.train.output, "train", [cfg.train.dataset, cfg.train.cache])),
        "eval": Stage(cfg.eval, run_eval, clear_eval),
        "bench": Stage(cfg.bench, lambda _resume: bench(False)),  # measures afresh every time
        "report": Stage(cfg.run, report),
    }


def run_pipeline(cfg: PipelineConfig, from_stage: str | None = None) -> dict[str, Any]:
    """Run every unfinished stage; returns the run state (fingerprints and timings)."""
    cfg = resolve(cfg)
    root = Path(cfg.run.root)
    root.mkdir(parents=True, exist_ok=True)
    state_path = root / "run_state.json"
    state = json.loads(state_path.read_text()) if state_path.exists() else {"stages": {}}
    write_resolved_config(root, "run", cfg)
    redo = STAGES.index(from_stage) if from_stage else len(STAGES)
    upstream = ""
    for i, (name, stage) in enumerate(_stages(cfg).items()):
        fp = fingerprint(stage.section, upstream)
        record = state["stages"].get(name, {})
        same = i < redo and record.get("fingerprint") == fp
        if same and record.get("status", "done") == "done":
            print(f"[run] {name:8s} up to date ({record.get('seconds', 0):.0f} s when run), skipped")
            upstream = fp
            continue
        # This stage's output changes from here on, and later stages were built on it: they must rerun.
        for later in STAGES[i + (1 if same else 0):]:
            state["stages"].pop(later, None)
        write_json_atomic(state_path, state)
        if same:
            print(f"[run] {name:8s} resuming the interrupted run ...", flush=True)
        else:
            stage.clear()  # not yet recorded as started: an interrupted clear is redone
            print(f"[run] {name:8s} running ...", flush=True)
        state["stages"][name] = {"fingerprint": fp, "status": "started"}
        write_json_atomic(state_path, state)
        start = time.time()
        code = stage.run(True)
        if code:
            raise SystemExit(f"[run] stage {name} failed with exit code {code}; "
                             f"fix it and re-run `wam4d run` (finished stages are kept, this one resumes)")
        state["stages"][name] = {"fingerprint": fp, "status": "done", "seconds": round(time.time() - start, 1)}
        write_json_atomic(state_path, state)
        print(f"[run] {name:8s} done in {state['stages'][name]['seconds']:.0f} s")
        upstream = fp
    total = sum(s.get("seconds", 0) for s in state["stages"].values())
    print(f"[run] all stages finished; stage time {total:.0f} s; outputs in {root.resolve()}")
    return state


def cli_run(cfg: PipelineConfig, args: argparse.Namespace) -> int:
    run_pipeline(cfg, getattr(args, "from_stage", None))
    return 0
