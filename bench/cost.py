"""``wam4d bench cost``: what alignment costs per optimisation step, by target source.

The same model, data, batch and seed (read from a train run's recorded
configuration) is trained in three modes through the one ``Trainer.step``:
``baseline`` (no alignment), ``cached`` (targets from the feature cache) and
``online`` (the teacher runs inside the step: the cache's teacher, Trace
Anything included, rebuilt from the arguments the cache records). Method:

- warm-up steps per mode are discarded, and ``block_warmup`` steps before
  each measured block (the first step after a switch of mode pays for the
  other mode's memory and caches: single steps of 2.5x the median were seen
  at the base preset);
- then interleaved measured blocks (baseline, cached, online, baseline, ...)
  so that machine drift cancels; per mode the median step time with its
  min-max, the data-wait share and, for online, the teacher's share;
- ratios cached/baseline and online/cached are computed block by block
  (paired), and reported as the median with the min-max over blocks;
- peak memory per mode from a fresh process per mode (CPU: peak RSS of that
  process while it trains, GPU: the allocator's peak), so modes cannot inherit
  each other's (the probes run side by side: peaks are per process, so they do
  not mix). On CPU the kernel's high-water mark is reset once the trainer is
  built: a transient peak of start-up (imports, reading the dataset) would
  otherwise hide every difference between the modes' steps;
- extra trainable parameters = trainable parameters beyond the backbone (P_h).

The goal the cached mode is judged against: a cached step costs at most
:data:`TIME_GOAL` (1.5 %) more than a baseline step on top of the model's own
*floor*, the share of a step's multiply-adds that the alignment adds
(projectors and the losses' matrix products, counted on one step of each mode,
:mod:`wam4d.bench.arithmetic`): cached/baseline <= 1 + floor + 0.015. The
floor is about 0.3 % at the ``base`` preset and up, where the limit stays near the
paper's 1.5 %, and about 4 % at ``default``, whose projectors are as wide as
its blocks: there a cost of 1.5 % is below what the method's arithmetic
allows, and judging it so would report a failure that no implementation can
avoid. A result without a counted floor (recorded before it was) is judged
against 1.015 and says so. The verdict is ``holds`` (the whole min-max interval
is at or below the limit), ``fails`` (all of it above) or ``undecided``; a
warning is logged and written (``warnings`` in ``cost.json``, a line in
``cost.md``, the run report) when the interval is wider than the goal's band of
+-1.5 % (max - min > 0.03), or when a single block gives no interval at all:
such a measurement cannot tell whether the goal holds.

Output: ``cost.md`` (the paper's table shape) and ``cost.json`` with the
hardware (CPU model, cores, RAM, GPU), versions and full configuration.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from wam4d.config import BenchConfig, TrainConfig
from wam4d.configtools import build, to_dict
from wam4d.errors import Wam4dError
from wam4d.outputs import check_apart
from wam4d.progress import bar, get_logger
from wam4d.provenance import (
    describe_hardware,
    environment,
    host_hardware,
    write_json_atomic,
    write_resolved_config,
)

log = get_logger("wam4d.bench")

# The goal: a cached step costs at most this fraction more than a baseline step, beyond the
# alignment's own arithmetic (the paper reports +2.7 %; results/bench_cost/README.md judges
# its measurements against 1.5 %).
TIME_GOAL = 0.015


def run_config(bench: BenchConfig) -> TrainConfig:
    """The train run's recorded configuration, adjusted for benchmarking."""
    import yaml

    path = Path(bench.train_run) / "train_config.yaml"
    if not path.exists():
        raise Wam4dError(f"bench.train_run: {path} not found; train a run first (`wam4d train`) "
                         "or point bench.train_run at a run directory")
    recorded = yaml.safe_load(path.read_text())["config"]
    cfg = build(TrainConfig, recorded, f"{path} (config)")
    changes: dict[str, Any] = {"ckpt_every": 10**9, "val_every": 10**9, "log_every": 10**9}
    if bench.preset:
        changes["preset"] = bench.preset
    if bench.batch_size:
        changes["batch_size"] = bench.batch_size
    if bench.steps:
        changes["steps"] = bench.steps
    if bench.teacher_weights:
        changes["teacher_weights"] = bench.teacher_weights
    return dataclasses.replace(cfg, **changes)


# Builds a run's parts for a mode's config (default: from its dataset and cache, ``build_run``).
PartsBuilder = Callable[[TrainConfig], Any]


def _trainer(cfg: TrainConfig, mode: str, out: Path, build_parts: PartsBuilder | None = None) -> Any:
    from wam4d.train.trainer import Trainer

    mode_cfg = dataclasses.replace(cfg, mode=mode, output=str(out / "runs" / mode))
    parts = build_parts(mode_cfg) if build_parts is not None else None
    trainer = Trainer(mode_cfg, overwrite=True, parts=parts)
    trainer.teacher_seconds = 0.0
    if trainer.online is not None:
        inner = trainer.online.targets

        def timed(batch: Any) -> Any:
            start = time.perf_counter()
            try:
                return inner(batch)
            finally:
                trainer.teacher_seconds += time.perf_counter() - start

        trainer.online.targets = timed
    return trainer


def _sync(trainer: Any) -> None:
    import torch

    if trainer.device.type == "cuda":
        torch.cuda.synchronize(trainer.device)


def time_modes(cfg: TrainConfig, bench: BenchConfig, out: Path,
               build_parts: PartsBuilder | None = None) -> dict[str, Any]:
    """Interleaved timing of every mode in this process."""
    from wam4d.bench.arithmetic import step_macs

    trainers = {m: _trainer(cfg, m, out, build_parts) for m in bench.modes}
    # one counted step per mode the floor compares (untimed: it is a warm-up step too)
    macs = {m: step_macs(t) for m, t in trainers.items() if m in ("baseline", "cached")}
    total = len(bench.modes) * (bench.warmup_steps + bench.blocks * (bench.block_warmup + bench.block_steps))
    progress = bar(total=total, desc="bench cost", unit="step")
    for trainer in trainers.values():
        for _ in range(bench.warmup_steps):
            trainer.step()
            progress.update(1)
    blocks: dict[str, list[dict[str, float]]] = {m: [] for m in bench.modes}
    for _ in range(bench.blocks):
        for mode, trainer in trainers.items():
            for _ in range(bench.block_warmup):  # not timed: the first step after a switch of mode
                trainer.step()  # pays for the other mode's memory and caches
                progress.update(1)
            steps, waits, calls = [], [], 0
            trainer.teacher_seconds = 0.0
            _sync(trainer)
            start = time.perf_counter()
            for _ in range(bench.block_steps):
                m = trainer.step()
                _sync(trainer)
                steps.append(m["time/step_s"])
                waits.append(m["time/data_wait_s"])
                calls += int(m["teacher_calls"])
                progress.update(1)
            wall = time.perf_counter() - start
            blocks[mode].append({"step_s": statistics.median(steps), "wall_s": wall,
                                 "data_wait_share": sum(waits) / max(sum(steps), 1e-12),
                                 "teacher_share": trainer.teacher_seconds / max(wall, 1e-12),
                                 "teacher_calls_per_step": calls / bench.block_steps,
                                 "all_step_s": steps})
    progress.close()
    params = {m: _param_counts(t) for m, t in trainers.items()}
    teacher = next((t.online.teacher.fingerprint() for t in trainers.values() if t.online), None)
    return {"blocks": blocks, "params": params, "teacher": teacher, "macs": macs}


def _param_counts(trainer: Any) -> dict[str, float]:
    model = sum(p.numel() for p in trainer.model.parameters())
    trainable = sum(p.numel() for p in trainer.trainable)
    frozen_extra = sum(p.numel() for p in trainer.objective.parameters() if not p.requires_grad)
    return {"model_params": model, "trainable_params": trainable,
            "extra_trainable_params": trainable - sum(p.numel() for p in trainer.model.parameters()
                                                       if p.requires_grad),
            "frozen_extra_params": frozen_extra}


def _rss_mb(field: str) -> float | None:
    """``VmRSS`` / ``VmHWM`` (peak) of this process in MiB, from /proc (None elsewhere)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _reset_peak_rss() -> bool:
    """Reset this process's peak RSS to its current RSS (Linux >= 4.0); False if impossible."""
    import gc

    gc.collect()
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return _rss_mb("VmHWM") is not None


def memory_probe(cfg: TrainConfig, mode: str, steps: int, out: Path,
                 build_parts: PartsBuilder | None = None) -> dict[str, float]:
    """Peak memory of ``steps`` steps of ``mode`` in this (fresh) process."""
    import torch

    trainer = _trainer(cfg, mode, out, build_parts)
    result = {"setup_rss_mb": _rss_mb("VmRSS") or 0.0, "setup_peak_rss_mb": _rss_mb("VmHWM") or 0.0}
    reset = _reset_peak_rss()
    for _ in range(steps):
        trainer.step()
    peak = _rss_mb("VmHWM") if reset else None
    result["peak_rss_mb"] = peak if peak is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result["peak_rss_scope"] = "training steps" if reset else "whole process (start-up included)"
    if trainer.device.type == "cuda":
        result["peak_gpu_mb"] = torch.cuda.max_memory_allocated(trainer.device) / 2**20
        result["gpu_total_mb"] = torch.cuda.get_device_properties(trainer.device).total_memory / 2**20
    return result


def probe_in_subprocesses(cfg: TrainConfig, modes: tuple[str, ...], steps: int,
                          out: Path) -> dict[str, dict[str, float]]:
    """Peak memory of each mode, each from its own fresh process.

    On CPU the probes run side by side (peak RSS is per process); on GPU one
    after the other, so that one probe's allocations cannot starve another's.
    """
    import torch

    side_by_side = not torch.cuda.is_available()
    procs, outputs = {}, {}
    for mode in modes:
        spec = out / f"probe_{mode}.json"
        write_json_atomic(spec, {"config": to_dict(cfg), "mode": mode, "steps": steps, "out": str(out)})
        procs[mode] = subprocess.Popen([sys.executable, "-m", "wam4d.bench.cost", str(spec)],
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                       env={**os.environ, "WAM4D_QUIET": "1"})
        if not side_by_side:
            outputs[mode] = procs[mode].communicate()
    results = {}
    for mode, proc in procs.items():
        stdout, stderr = outputs.get(mode) or proc.communicate()
        if proc.returncode != 0:
            raise Wam4dError(f"mode {mode}: its memory probe (a fresh process) failed:\n{stderr[-2000:]}")
        results[mode] = json.loads(stdout.strip().splitlines()[-1])
    return results


def _spread(values: list[float]) -> dict[str, float]:
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def summarise(timing: dict[str, Any], memory: dict[str, dict[str, float]], cfg: TrainConfig,
              bench: BenchConfig) -> dict[str, Any]:
    blocks = timing["blocks"]
    modes: dict[str, Any] = {}
    for mode, rows in blocks.items():
        all_steps = [s for r in rows for s in r["all_step_s"]]
        step = _spread(all_steps)
        modes[mode] = {
            "step_s": step,
            "projected_total_h": step["median"] * cfg.steps / 3600,
            "data_wait_share": statistics.median(r["data_wait_share"] for r in rows),
            "teacher_share": statistics.median(r["teacher_share"] for r in rows),
            "teacher_calls_per_step": statistics.median(r["teacher_calls_per_step"] for r in rows),
            "extra_trainable_mib": timing["params"][mode]["extra_trainable_params"] * 4 / 2**20,
            "params": timing["params"][mode],
            "memory": memory.get(mode, {}),
            "block_step_s": [[round(x, 4) for x in r["all_step_s"]] for r in rows],
        }
    ratios = {}
    for num, den in (("cached", "baseline"), ("online", "cached"), ("online", "baseline")):
        if num in blocks and den in blocks:
            ratios[f"{num}/{den}"] = _spread([a["step_s"] / b["step_s"]
                                              for a, b in zip(blocks[num], blocks[den], strict=True)])
    from wam4d.bench.arithmetic import floor

    return {"modes": modes, "ratios": ratios, "teacher": timing.get("teacher"),
            "arithmetic": floor(timing.get("macs", {})),
            "train_config": to_dict(cfg), "bench_config": to_dict(bench),
            "hardware": _hardware(), "environment": environment()}


def _hardware() -> dict[str, Any]:
    import torch

    hw: dict[str, Any] = {**host_hardware(), "torch_threads": torch.get_num_threads()}
    if torch.cuda.is_available():
        hw["gpu"] = torch.cuda.get_device_name(0)
        hw["gpu_gib"] = round(torch.cuda.get_device_properties(0).total_memory / 2**30, 1)
    return hw


def judge(result: dict[str, Any]) -> dict[str, Any] | None:
    """cached/baseline against the goal on top of the model's floor (module docstring):
    verdict, what it was judged against (``basis``) and whether the interval can tell."""
    ratio = result["ratios"].get("cached/baseline")
    if ratio is None:
        return None
    floor = (result.get("arithmetic") or {}).get("floor")
    limit = round(1 + TIME_GOAL + max(floor or 0.0, 0.0), 4)
    goal = f"{100 * TIME_GOAL:g} %"
    if floor is None:
        basis = f"the {goal} goal alone (no arithmetic floor recorded with this measurement)"
    else:
        basis = (f"the {goal} goal on top of this model's floor: the alignment adds {100 * floor:.1f} % "
                 f"to a step's multiply-adds (projectors and loss products, counted on one step of "
                 f"each mode), a cost no implementation avoids at this size")
    blocks = int(result.get("bench_config", {}).get("blocks", 0)) or None
    verdict = "holds" if ratio["max"] <= limit else "fails" if ratio["min"] > limit else "undecided"
    if blocks == 1:
        verdict = "undecided"
    short = goal if floor is None else f"{goal} above this model's {100 * floor:.1f} % floor"
    return {"ratio": "cached/baseline", "limit": limit, "floor": floor, "basis": basis, "short": short,
            "verdict": verdict, "blocks": blocks,
            "too_wide": blocks == 1 or ratio["max"] - ratio["min"] > 2 * TIME_GOAL, **ratio}


def goal_line(j: dict[str, Any]) -> str:
    """The verdict as one sentence that says what it judged against."""
    return f"cached/baseline <= {j['limit']:g}, {j['basis']}"


def cost_warnings(result: dict[str, Any]) -> list[str]:
    """What a reader of the cost table must be told (see the module docstring)."""
    j = judge(result)
    if j is None or not j["too_wide"]:
        return []
    goal = f"the goal (cached/baseline <= {j['limit']:g}: {j['short']})"
    if j["blocks"] == 1:
        return [f"bench cost: cached/baseline {j['median']:.3f} from a single block: no interval, so "
                f"it cannot be judged against {goal}; set bench.blocks >= 3"]
    consequence = ("so this measurement cannot tell whether the goal holds" if j["verdict"] == "undecided"
                   else f"so only the verdict ({j['verdict']}: the whole interval is on one side of "
                   f"{j['limit']:g}) is measured, not the size of the cost")
    return [f"bench cost: cached/baseline {j['median']:.3f} [{j['min']:.3f}-{j['max']:.3f}] over "
            f"{j['blocks'] or 'the'} blocks: the interval is wider than {goal}, {consequence}; "
            "measure on an idle machine, with more blocks (bench.blocks) or longer ones (bench.block_steps)"]


def markdown(result: dict[str, Any]) -> str:
    """The cost table in the shape of the paper's appendix, plus what it lacks."""
    modes = result["modes"]
    mem_key = "peak_gpu_mb" if any("peak_gpu_mb" in m["memory"] for m in modes.values()) else "peak_rss_mb"
    base_mem = modes.get("baseline", {}).get("memory", {}).get(mem_key)
    lines = ["| mode | time / step (s) [min-max] | peak memory (MiB) | memory vs baseline | "
             "projected total (h) | extra trainable (MiB) | data wait | teacher share | teacher calls / step |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, m in modes.items():
        mem = m["memory"].get(mem_key)
        mem_text = f"{mem:.0f}" if mem else "-"
        rel = f"{(mem / base_mem - 1) * 100:+.1f} %" if mem and base_mem else "-"
        s = m["step_s"]
        lines.append(f"| {name} | {s['median']:.4f} [{s['min']:.4f}-{s['max']:.4f}] | {mem_text} | {rel} | "
                     f"{m['projected_total_h']:.2f} | {m['extra_trainable_mib']:.2f} | "
                     f"{m['data_wait_share'] * 100:.1f} % | {m['teacher_share'] * 100:.1f} % | "
                     f"{m['teacher_calls_per_step']:.1f} |")
    lines.append("")
    lines.append("| ratio (paired over blocks) | median | min-max |")
    lines.append("|---|---|---|")
    for name, r in result["ratios"].items():
        lines.append(f"| {name} step time | {r['median']:.3f} | {r['min']:.3f}-{r['max']:.3f} |")
    cfg, hw = result["train_config"], result["hardware"]
    params = next(iter(modes.values()))["params"]["model_params"]
    lines += ["", f"Model: {cfg['backbone']} preset {cfg['preset']} ({params / 1e6:.2f} M parameters), "
              f"batch {cfg['batch_size']}, {cfg['steps']} steps projected.{_teacher_note(result)} "
              f"Hardware: {describe_hardware(hw)}. Memory: {_memory_note(modes, mem_key)}."]
    j = judge(result)
    if j is not None:
        lines += ["", f"Goal: {goal_line(j)}: **{j['verdict']}**."]
    lines += [f"\n**Warning:** {w}" for w in cost_warnings(result)]
    return "\n".join(lines) + "\n"


def _teacher_note(result: dict[str, Any]) -> str:
    """Which teacher the online mode ran (the cache's, rebuilt from its recorded arguments)."""
    fp = result.get("teacher")
    if not fp:
        return ""
    args = fp.get("args", {})
    shown = ", ".join(f"{k} {args[k]}" for k in ("preset", "init", "height", "width") if k in args)
    precision = f", {fp['precision']}" if "precision" in fp else ""
    return f" Online teacher: {fp['name']}{f' ({shown}{precision})' if shown else ''}."


def _memory_note(modes: dict[str, Any], mem_key: str) -> str:
    if mem_key == "peak_gpu_mb":
        return "GPU allocator peak of a fresh process per mode"
    scopes = {m["memory"].get("peak_rss_scope", "whole process") for m in modes.values()}
    return f"peak RSS of a fresh process per mode, over its {' / '.join(sorted(scopes))}"


def bench_cost(bench: BenchConfig, overwrite: bool = False) -> dict[str, Any]:
    out = Path(bench.output)
    if (out / "cost.json").exists() and not overwrite:
        raise Wam4dError(f"{out}/cost.json exists; pass --overwrite to measure again")
    cfg = run_config(bench)
    check_apart(out, "bench.output", {"bench.train_run": bench.train_run,
                                      "the run's train.dataset": cfg.dataset,
                                      "the run's train.cache": cfg.cache if set(bench.modes) - {"baseline"} else ""})
    out.mkdir(parents=True, exist_ok=True)
    write_resolved_config(out, "bench", bench, extra={"train_config": cfg})
    memory = probe_in_subprocesses(cfg, bench.modes, bench.memory_steps, out)
    timing = time_modes(cfg, bench, out)
    result = summarise(timing, memory, cfg, bench)
    result["goal"], result["warnings"] = judge(result), cost_warnings(result)
    for warning in result["warnings"]:
        log.warning(warning)
    write_json_atomic(out / "cost.json", result)
    (out / "cost.md").write_text(markdown(result))
    print((out / "cost.md").read_text())
    return result


def cli_bench(section: BenchConfig, args: argparse.Namespace) -> int:
    bench_cost(section, overwrite=getattr(args, "overwrite", False))
    return 0


def _probe_main(spec_path: str) -> None:
    spec = json.loads(Path(spec_path).read_text())
    cfg = build(TrainConfig, spec["config"], "bench probe")
    print(json.dumps(memory_probe(cfg, spec["mode"], spec["steps"], Path(spec["out"]))))


if __name__ == "__main__":
    _probe_main(sys.argv[1])
