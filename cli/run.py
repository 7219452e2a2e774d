"""``wam4d run``: every stage in order on one pipeline.yaml, skipping finished ones.

collect -> extract -> train (cached) -> eval (clean + perturbation suite) ->
bench cost -> report. All outputs go under ``run.root``; each stage's paths
are set from it so the stages always chain. A *profile* (``run.profile``)
sets sizes for the budget at hand, but only for fields that neither
pipeline.yaml nor the command line sets (a key written there wins, even when
it equals the default; the shipped pipeline.yaml shows every key commented
out). Paths that chain the stages are set by the run, with a warning when
that replaces a given value.

A stage counts as finished when ``<root>/run_state.json`` holds its
fingerprint (a hash of its resolved section, its code version
(:mod:`wam4d.code_version`) and the fingerprints of the stages before it)
marked done, and its outputs are still the ones recorded then (every file's
path, size and modification time): a deleted checkpoint or a dataset collected
again by hand makes the stage run again, and every later one. A stage that was started with the same
fingerprint but not finished (the run was interrupted) is resumed, keeping
what it had written. A stage whose fingerprint changed has its old output
deleted first (only folders that wam4d marked as that stage's output; see
:mod:`wam4d.outputs`) and runs afresh, and so does every later one; ``--from
STAGE`` does the same by hand.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from wam4d import writer_lock
from wam4d.code_version import CODE_VERSIONS, code_identity
from wam4d.config import PipelineConfig
from wam4d.configtools import to_dict
from wam4d.errors import Wam4dError
from wam4d.fingerprint import digest, section_identity
from wam4d.progress import get_logger
from wam4d.provenance import write_json_atomic, write_resolved_config
from wam4d.threads import usable_cores

log = get_logger("wam4d.run")

STAGES = ("collect", "extract", "train", "eval", "bench", "report")

# Settings per profile, applied to the fields neither pipeline.yaml nor the command line sets. "quick"
# is the README's main job (15 minutes on a 2-core CPU: four tasks, the recipe's levers); "tiny" is
# for tests (seconds per stage); "paper" uses the full counts and levels (hours; never in CI).
QUICK_TASKS = ("button-press-v3", "drawer-open-v3", "door-open-v3", "handle-press-v3")
PROFILES: dict[str, dict[str, dict[str, Any]]] = {
    "tiny": {
        "collect": {"tasks": ["reach-v3"], "episodes_per_task": 2, "horizon": 100, "image_size": 64},
        "extract": {"clip_frames": 16},
        "run": {"extract_ranks": 1},
        "train": {"steps": 6, "batch_size": 4, "num_workers": 0, "log_every": 2, "ckpt_every": 3,
                  "val_every": 3, "val_windows": 8, "preset": "tiny", "image_size": 32,
                  "frame_stride": 2, "action_chunk": 4, "ema": 0.9, "val_fraction": 0.5},
        "eval": {"episodes_per_task": 1, "horizon": 20, "videos_per_condition": 2, "workers": 1},
        "bench": {"warmup_steps": 1, "block_steps": 2, "blocks": 1, "memory_steps": 1},
    },
    "quick": {
        # Tasks whose target the 64-px camera shows: reach-v3's and push-v3's goal markers (the
        # defaults' other two) cover 1-4 pixels and are not in the state, so no policy can see
        # where to go (results/pipeline_run/README.md).
        "collect": {"episodes_per_task": 20, "tasks": list(QUICK_TASKS)},
        # the v3 recipe's levers (results/metaworld_cpu_v3/recipe), at the steps 15 minutes allow
        "train": {"steps": 1200, "batch_size": 32, "patch": 16, "action_norm": "minmax"},
        # lockstep: 1.44x the episodes per minute on 2 CPU cores, outcomes unchanged (results/bench_eval);
        # horizon 1.4x the longest demonstration (door-open-v3, 107 steps)
        "eval": {"episodes_per_task": 5, "videos_per_condition": 2, "batch_envs": 4,
                 "flow_steps": 5, "horizon": 150},
        "bench": {"warmup_steps": 2, "block_steps": 4, "blocks": 2, "memory_steps": 2},
    },
    "paper": {
        "collect": {"episodes_per_task": 100},
        "train": {"steps": 30000},
        "eval": {"episodes_per_task": 50, "videos_per_condition": 2},
        "bench": {"warmup_steps": 5, "block_steps": 10, "blocks": 5},
    },
}


def _with_profile(section: Any, name: str, values: dict[str, Any], given: frozenset[str]) -> Any:
    """``section`` with the profile's ``values`` applied to the fields neither the file nor the
    command line gave (``given`` holds their dotted names, e.g. ``train.steps``)."""
    changes = {}
    for key, value in values.items():
        if f"{name}.{key}" not in given:
            changes[key] = tuple(value) if isinstance(getattr(section, key), tuple) else value
    return dataclasses.replace(section, **changes) if changes else section


# What ``wam4d run`` sets itself so that the stages chain (anything given is replaced, with a word).
def _forced(root: Path) -> dict[str, dict[str, Any]]:
    dataset, cache, train = str(root / "dataset"), str(root / "cache"), str(root / "train")
    return {"collect": {"output": dataset},
            "extract": {"dataset": dataset, "output": cache},
            "train": {"dataset": dataset, "cache": cache, "output": train, "mode": "cached"},
            "eval": {"checkpoint": train, "output": str(root / "eval")},
            "bench": {"train_run": train, "output": str(root / "bench")}}


def resolve(cfg: PipelineConfig, given: frozenset[str] = frozenset()) -> PipelineConfig:
    """Apply the profile to the fields not ``given`` and chain every stage's paths under
    ``run.root`` (a given value that the chaining replaces is reported)."""
    root = Path(cfg.run.root)
    sections = {name: getattr(cfg, name) for name in ("collect", "extract", "train", "eval", "bench", "run")}
    for name, values in PROFILES[cfg.run.profile].items():
        sections[name] = _with_profile(sections[name], name, values, given)
    for name, values in _forced(root).items():
        for key, value in values.items():
            current = getattr(sections[name], key)
            if f"{name}.{key}" in given and current != value:
                log.warning("wam4d run sets %s.%s = %s (was %s) so that the stages chain",
                            name, key, value, current)
        sections[name] = dataclasses.replace(sections[name], **values)
    return dataclasses.replace(cfg, **sections)


def fingerprint(section: Any, upstream: str, stage: str = "") -> str:
    """A stage's identity: its section's result fields, as ``wam4d compare`` counts them (the
    eval stage runs the suite, so its rollout identity), its code version once bumped, and the
    fingerprint of the stages before it."""
    parts = section if isinstance(section, tuple) else (section,)
    code = code_identity(stage) if stage in CODE_VERSIONS else {}
    return digest({"section": [section_identity("suite", s) for s in parts], "upstream": upstream,
                   **code})


def outputs_identity(paths: list[Path]) -> str:
    """Every file under ``paths``: relative path, size and modification time (stat only, no
    reads), so a deleted, added or rewritten output file changes it."""
    entries = []
    for root in paths:
        files = sorted(root.rglob("*")) if root.is_dir() else [root] if root.exists() else []
        entries.append([str(root), [(str(f.relative_to(root)) if root.is_dir() else "", f.stat().st_size,
                                     f.stat().st_mtime_ns) for f in files if f.is_file()]])
    return digest(entries)


def extract_stage(cfg: PipelineConfig, resume: bool) -> int:
    """Extraction, over one torchrun rank per core (``run.extract_ranks``) when that is > 1."""
    ranks = cfg.run.extract_ranks or usable_cores()
    if ranks <= 1:
        from wam4d.extract.job import extract, report

        summary = extract(cfg.extract, store=cfg.store, resume=resume)
        print(report(summary, cfg.extract.output))
        return 1 if summary.failed else 0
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
    outputs: tuple[Path, ...] = ()  # what it writes, checked before it is skipped


def _stages(cfg: PipelineConfig) -> dict[str, Stage]:
    from wam4d.outputs import remove_output

    def collect(resume: bool) -> int:
        from wam4d.collect.job import collect

        collect(cfg.collect, resume=resume)
        return 0

    def train(resume: bool) -> int:
        from wam4d.train.trainer import train

        train(cfg.train, store=cfg.store, resume=resume)
        return 0

    def evaluate(resume: bool) -> int:
        from wam4d.analysis.run import evaluate

        evaluate(cfg.eval, "suite", resume=resume)
        evaluate(cfg.eval, "viz-perturbations", resume=resume)
        return 0

    def bench(_resume: bool) -> int:  # measures afresh every time
        from wam4d.bench.cost import bench_cost

        bench_cost(cfg.bench, overwrite=True)
        return 0

    def report(_resume: bool) -> int:
        from wam4d.cli.report import write_report

        path = write_report(cfg)
        print(f"report: {path.resolve()}")
        return 0

    def clear_collect() -> None:
        from wam4d.collect.job import remove_outputs

        remove_outputs(cfg.collect)

    def clear_eval() -> None:
        from wam4d.eval.runner import model_name

        remove_output(Path(cfg.eval.output) / "suite" / model_name(cfg.eval), "eval", [cfg.eval.checkpoint])

    from wam4d.eval.runner import model_name
    from wam4d.extract.job import remove_cache

    root = Path(cfg.run.root)
    return {
        "collect": Stage(cfg.collect, collect, clear_collect, (Path(cfg.collect.output),)),
        "extract": Stage((cfg.extract, cfg.store), lambda resume: extract_stage(cfg, resume),
                         lambda: remove_cache(cfg.extract.output, cfg.extract.dataset),
                         (Path(cfg.extract.output),)),
        "train": Stage(cfg.train, train,
                       lambda: remove_output(cfg.train.output, "train", [cfg.train.dataset, cfg.train.cache]),
                       (Path(cfg.train.output) / "checkpoints",)),
        "eval": Stage(cfg.eval, evaluate, clear_eval,
                      (Path(cfg.eval.output) / "suite" / model_name(cfg.eval),)),
        "bench": Stage(cfg.bench, bench, outputs=(Path(cfg.bench.output),)),
        "report": Stage(cfg.run, report, outputs=(root / "report.md", root / "report.html")),
    }


def run_pipeline(cfg: PipelineConfig, from_stage: str | None = None,
                 given: frozenset[str] = frozenset()) -> dict[str, Any]:
    """Run every unfinished stage; returns the run state (fingerprints and timings).

    ``given``: the dotted keys the file and command line set (the profile leaves them).
    """
    cfg = resolve(cfg, given)
    root = Path(cfg.run.root)
    writer_lock.hold(root, "run.root")  # one `wam4d run` per root: run_state.json has one writer
    state_path = root / "run_state.json"
    state = json.loads(state_path.read_text()) if state_path.exists() else {"stages": {}}
    write_resolved_config(root, "run", cfg)
    redo = STAGES.index(from_stage) if from_stage else len(STAGES)
    upstream = ""
    for i, (name, stage) in enumerate(_stages(cfg).items()):
        fp = fingerprint(stage.section, upstream, name)
        record = state["stages"].get(name, {})
        same = i < redo and record.get("fingerprint") == fp
        done = same and record.get("status", "done") == "done"
        if done and record.get("outputs", outputs_identity(list(stage.outputs))) != \
                outputs_identity(list(stage.outputs)):
            print(f"[run] {name:8s} its outputs changed since it finished "
                  f"({', '.join(map(str, stage.outputs))}): running it again", flush=True)
            same = done = False
        if done:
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
            why = (" (its configuration, code version or an earlier stage changed)"
                   if record.get("fingerprint") not in (None, fp) else "")
            print(f"[run] {name:8s} running{why} ...", flush=True)
        state["stages"][name] = {"fingerprint": fp, "status": "started"}
        write_json_atomic(state_path, state)
        start = time.time()
        code = stage.run(True)
        if code:
            raise Wam4dError(f"stage {name} failed (exit status {code}); fix it and re-run "
                             "`wam4d run` (finished stages are kept, this one resumes)")
        state["stages"][name] = {"fingerprint": fp, "status": "done", "seconds": round(time.time() - start, 1),
                                 "outputs": outputs_identity(list(stage.outputs))}
        write_json_atomic(state_path, state)
        print(f"[run] {name:8s} done in {state['stages'][name]['seconds']:.0f} s")
        upstream = fp
    total = sum(s.get("seconds", 0) for s in state["stages"].values())
    print(f"[run] all stages finished; stage time {total:.0f} s; outputs in {root.resolve()}")
    return state


def cli_run(cfg: PipelineConfig, args: argparse.Namespace) -> int:
    run_pipeline(cfg, getattr(args, "from_stage", None), frozenset(getattr(args, "given", ()) or ()))
    return 0
