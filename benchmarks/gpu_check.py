"""A prepared GPU check of wam4d: a bf16 training step, Trace Anything's cost and precision,
the baseline / cached / online training cost and a Wan-layout step, sized for 9 minutes on
one GPU.

    python benchmarks/gpu_check.py [--out DIR] [--budget 540] [--parts train_step ...]
    python benchmarks/gpu_check.py --dry-run    # CPU, tiny sizes, the same code paths (CI)

It runs from a copy of the source tree on a machine that has PyTorch but not
wam4d's install (no zarr, no lerobot, no network): pyproject.toml's
``package-dir`` is mapped onto the tree by an import finder, and each part
imports only the modules listed for it in ``MODULES``; a missing package fails
that part with its name and what needs it. Parts, in this order:

- ``train_step``: tiny WAM and tiny Trace Anything, cached and online modes
  under bf16 autocast through ``Trainer.step``; losses, gradient norms and
  parameters must stay finite, P_h must move, and the online targets must equal
  the cached ones (the same teacher, stored as float16);
- ``trace_anything``: the full network (random init) on 40-frame clips at
  256 x 320: frames/s, peak memory and the relative L2 deviation of the
  features of every precision the teacher offers from its fp32 features;
- ``cost``: ``wam4d bench cost``'s own measurement (``wam4d.bench.cost``) at
  the ``large`` WAM preset on synthetic episodes (``wam4d.train.synthetic``),
  with Trace Anything full as the online teacher;
- ``wan_step``: one training step of the ``wan`` backbone in Wan2.2-TI2V-5B's layout at the
  largest depth that fits, and its VAE's share of the step (``gpu_check_wan.py``); skipped
  with a note where diffusers is not installed.

Each part has a time budget; a part that no longer fits the total budget is
skipped with a note, and a failing part is recorded while the next one runs.
``gpu_check.json`` and ``gpu_check.md`` are written into ``--out`` (default
``$OUT``, else ``./gpu_check_out``) after every part.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.abc
import importlib.util
import math
import os
import sys
import tempfile
import time
import tomllib
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType, SimpleNamespace
from typing import Any

from gpu_check_run import (
    all_finite,
    device_info,
    free_memory,
    peak_memory_mib,
    rel_l2,
    run_parts,
    sync,
    torch_mod,
    write_report,
)
from gpu_check_wan import DRY_WAN, GPU_WAN, part_wan_step

ROOT = Path(__file__).resolve().parent.parent

# The wam4d modules each part imports, by the short name the code uses
# (when a module moves, change its path here).
MODULES: dict[str, dict[str, str]] = {
    "info": {"provenance": "wam4d.provenance"},
    "train_step": {"config": "wam4d.config", "configtools": "wam4d.configtools",
                   "synthetic": "wam4d.train.synthetic", "trainer": "wam4d.train.trainer",
                   "data": "wam4d.train.data"},
    "trace_anything": {"teacher": "wam4d.extract.teacher",
                       "trace_anything": "wam4d.extract.trace_anything"},
    "cost": {"config": "wam4d.config", "configtools": "wam4d.configtools",
             "synthetic": "wam4d.train.synthetic", "cost": "wam4d.bench.cost"},
    "wan_step": {"config": "wam4d.config", "configtools": "wam4d.configtools",
                 "synthetic": "wam4d.train.synthetic", "trainer": "wam4d.train.trainer",
                 "data": "wam4d.train.data", "inputs": "wam4d.models.inputs",
                 "wan": "wam4d.models.wan"},
}

# What the third-party packages a module may import are for (for the error message).
NEEDED_FOR = {"yaml": "reading YAML configs (PyYAML)", "tqdm": "progress bars",
              "cv2": "resizing frames in wam4d.models.inputs (opencv-python-headless)",
              "numpy": "all array work", "zarr": "the on-disk feature cache",
              "lerobot": "reading LeRobot datasets", "google_crc32c": "cache shard checksums"}


# ------------------------------------------------------------------ imports from the tree

class SourceTreeFinder(importlib.abc.MetaPathFinder):
    """Finds the packages of pyproject's ``package-dir`` in a source tree (no install needed);
    their submodules are then found through each package's ``__path__``."""

    def __init__(self, root: Path):
        meta = tomllib.loads((root / "pyproject.toml").read_text())
        dirs = meta.get("tool", {}).get("setuptools", {}).get("package-dir")
        if not dirs:
            raise SystemExit(f"gpu_check: {root}/pyproject.toml has no [tool.setuptools] package-dir")
        self.dirs = {pkg: (root / folder).resolve() for pkg, folder in dirs.items()}

    def find_spec(self, fullname: str, path: Any = None, target: Any = None) -> Any:
        folder = self.dirs.get(fullname)
        if folder is None:
            return None
        return importlib.util.spec_from_file_location(
            fullname, folder / "__init__.py", submodule_search_locations=[str(folder)])


def use_source_tree(root: Path = ROOT) -> SourceTreeFinder:
    """Import wam4d from ``root`` ahead of any installed copy (call before importing wam4d)."""
    loaded = sys.modules.get("wam4d")
    if loaded is not None and not str(getattr(loaded, "__file__", "")).startswith(str(root)):
        raise SystemExit(f"gpu_check: wam4d was already imported from {loaded.__file__}, not {root}")
    finder = SourceTreeFinder(root)
    sys.meta_path.insert(0, finder)
    return finder


class MissingPackage(RuntimeError):
    """A package a part's modules import is not installed."""


def need(part: str) -> SimpleNamespace:
    """The modules of ``part`` (see MODULES), or a MissingPackage naming what is missing."""
    mods: dict[str, ModuleType] = {}
    for alias, name in MODULES[part].items():
        try:
            mods[alias] = importlib.import_module(name)
        except ModuleNotFoundError as err:
            missing = (err.name or "?").split(".")[0]
            if missing == "wam4d":
                raise RuntimeError(f"{name} is not in the source tree {ROOT} ({err}); update "
                                   "MODULES at the top of benchmarks/gpu_check.py") from None
            why = NEEDED_FOR.get(missing, "a top-level import of that module")
            raise MissingPackage(f"part {part}: importing {name} needs the Python package "
                                 f"{missing!r}, which is not installed here (used for {why})") from None
    return SimpleNamespace(**mods)


# ------------------------------------------------------------------ sizes

@dataclass(frozen=True)
class Sizes:
    """Everything that differs between the GPU check and its CPU dry run."""

    device: str
    threads: int
    ta: dict[str, Any]  # trace_anything part: teacher args, frames, repeats
    step: dict[str, Any]  # train_step part: train fields, data, teacher args, steps
    cost: dict[str, Any]  # cost part: train fields, data, teacher args, bench fields
    wan: dict[str, Any]  # wan_step part: transformer / VAE configs, depths, train fields, data
    budgets: dict[str, tuple[float, float]] = field(default_factory=lambda: {
        "train_step": (60.0, 15.0), "trace_anything": (150.0, 60.0), "cost": (240.0, 90.0),
        "wan_step": (150.0, 60.0)})


TINY_TA = {"preset": "tiny", "init": "random", "height": 64, "width": 96, "max_frames": 12}
STEP = {"train": {"preset": "tiny", "image_size": 32, "patch": 8, "future_frames": 2, "frame_stride": 2,
                  "action_chunk": 4, "batch_size": 4, "precision": "bf16", "grad_ratio_every": 1,
                  "align": {"proj_dim": 16, "student_hidden": 16, "teacher_hidden": 16}},
        "data": {"episodes": 3, "length": 12, "clip_frames": 12, "frame_hw": (32, 48),
                 "cached": "teacher"},
        "teacher": TINY_TA, "steps": 3}

GPU = Sizes(
    device="cuda", threads=0,
    ta={"args": {"preset": "full", "height": 256, "width": 320}, "frames": 40, "repeats": 3},
    step=STEP,
    cost={"train": {"preset": "large", "steps": 30000, "image_size": 256, "patch": 32, "future_frames": 4,
                    "frame_stride": 4, "action_chunk": 16, "batch_size": 8,
                    "align": {"proj_dim": 2048, "student_hidden": 2048, "teacher_hidden": 3072,
                              "lambda_motion": 0.005, "lambda_dest": 0.01}},
          "data": {"episodes": 32, "length": 40, "clip_frames": 40, "frame_hw": (256, 320)},
          "teacher": {"preset": "full", "init": "random", "height": 256, "width": 320, "max_frames": 40},
          "bench": {"warmup_steps": 2, "block_steps": 3, "blocks": 3, "memory_steps": 2}},
    wan=GPU_WAN)

DRY = Sizes(
    device="cpu", threads=1,
    ta={"args": {"preset": "tiny", "height": 32, "width": 48}, "frames": 6, "repeats": 1},
    step=STEP,
    cost={"train": {"preset": "tiny", "image_size": 32, "patch": 8, "future_frames": 2, "frame_stride": 2,
                    "action_chunk": 4, "batch_size": 2,
                    "align": {"proj_dim": 16, "student_hidden": 16, "teacher_hidden": 16}},
          "data": {"episodes": 3, "length": 8, "clip_frames": 8, "frame_hw": (32, 48)},
          "teacher": {**TINY_TA, "max_frames": 8},
          "bench": {"warmup_steps": 1, "block_steps": 1, "blocks": 1, "memory_steps": 1}},
    wan=DRY_WAN)


def train_config(m: SimpleNamespace, sizes: Sizes, fields: dict[str, Any], mode: str,
                 output: str = "") -> Any:
    """A checked TrainConfig for the check: ``fields`` over the defaults, no logging or saving."""
    raw = m.configtools.to_dict(m.config.TrainConfig())
    align = {**raw["align"], **fields.get("align", {})}
    raw.update({k: v for k, v in fields.items() if k != "align"})
    raw.update(align=align, mode=mode, device=sizes.device, threads=sizes.threads, num_workers=0,
               video_scale=1.0, log_every=10**9, val_every=10**9, ckpt_every=10**9)
    if output:
        raw["output"] = output
    return m.configtools.build(m.config.TrainConfig, raw, "gpu_check train")


# ------------------------------------------------------------------ the parts

def part_train_step(sizes: Sizes, deadline: float) -> dict[str, Any]:
    """cached and online steps under bf16 autocast: finite, moving, targets agree."""
    m = need("train_step")
    s = sizes.step
    data = m.synthetic.SyntheticData(**s["data"])
    out: dict[str, Any] = {"modes": {}, "failed_checks": []}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("cached", "online"):
            cfg = train_config(m, sizes, s["train"], mode, f"{tmp}/{mode}")
            parts = m.synthetic.synthetic_run(cfg, data, "trace_anything", s["teacher"])
            trainer = m.trainer.Trainer(cfg, overwrite=True, parts=parts)
            row: dict[str, Any] = {"device": str(trainer.device),
                                   "autocast": str(getattr(trainer.autocast, "fast_dtype", "off"))}
            if mode == "online":
                batch = m.data.collate([trainer.train_set[i] for i in range(cfg.batch_size)])
                z, _ = trainer.online.targets(batch)
                cached = [parts.cache.read(parts.view, parts.feature, int(e), ids.numpy())
                          for e, ids in zip(batch["episode"], batch["frame_ids"], strict=True)]
                row["online_vs_cached_rel_l2"] = rel_l2(z.numpy(), cached)
            p_h = [p.detach().clone() for p in trainer.objective.aligner.p_h.parameters()]
            steps = [trainer.step() for _ in range(s["steps"])]
            last = steps[-1]
            row.update({k: v for k, v in last.items() if k.startswith(("loss/", "grad"))})
            row["steps"] = len(steps)
            row["step_s"] = last["time/step_s"]
            moved = sum(float((a.detach() - b).abs().max()) for a, b in
                        zip(trainer.objective.aligner.p_h.parameters(), p_h, strict=True))
            row["p_h_change"] = moved
            checks = {
                "losses finite": all(math.isfinite(v) for st in steps for k, v in st.items()
                                     if k.startswith("loss/")),
                "gradient norms finite": all(math.isfinite(st["grad_norm"]) and st["grad_norm"] > 0
                                             for st in steps),
                "parameters finite": all_finite(trainer.objective.parameters()),
                "P_h moved": moved > 0,
                "bf16 autocast": "bfloat16" in row["autocast"],
            }
            if mode == "online":
                checks["online targets = cached (float16 storage)"] = row["online_vs_cached_rel_l2"] < 1e-2
            row["checks"] = checks
            out["failed_checks"] += [f"{mode}: {k}" for k, ok in checks.items() if not ok]
            out["modes"][mode] = row
            del trainer, parts
            free_memory()
    return out


def part_trace_anything(sizes: Sizes, deadline: float) -> dict[str, Any]:
    """Frames/s, peak memory and feature deviation from fp32 for every offered precision."""
    import numpy as np

    torch = torch_mod()
    m = need("trace_anything")
    hints = typing.get_type_hints(m.trace_anything.TraceAnythingConfig)
    offered = [p for p in typing.get_args(hints["precision"]) if p != "auto"]
    order = ["fp32"] + [p for p in offered if p != "fp32"]
    n = sizes.ta["frames"]
    args = {**sizes.ta["args"], "init": "random", "device": sizes.device, "max_frames": n}
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(n, args["height"], args["width"], 3), dtype=np.uint8)
    clip = m.teacher.Clip(episode=0, camera="check", frame_ids=np.arange(n), frames=frames)
    out: dict[str, Any] = {"args": args, "offered": offered, "reference": "fp32", "precisions": {},
                           "tf32": {"matmul": torch.backends.cuda.matmul.allow_tf32,
                                    "cudnn": torch.backends.cudnn.allow_tf32}}
    ref = None
    for precision in order:
        if ref is not None and time.monotonic() > deadline:
            out["precisions"][precision] = {"skipped": "the part's time budget ran out"}
            continue
        free_memory()
        teacher = m.trace_anything.TraceAnythingTeacher.from_args({**args, "precision": precision})
        t0 = time.perf_counter()
        net = teacher.net
        sync()
        row: dict[str, Any] = {"build_s": time.perf_counter() - t0,
                               "params_m": sum(p.numel() for p in net.parameters()) / 1e6}
        first = teacher.encode(clip)["dec"]  # warm-up; features come back on the host
        times = []
        for _ in range(sizes.ta["repeats"]):
            t = time.perf_counter()
            feats = teacher.encode(clip)["dec"]
            times.append(time.perf_counter() - t)
        row["s_per_clip"] = sorted(times)[len(times) // 2]
        row["frames_per_s"] = n / row["s_per_clip"]
        row["peak_memory_mib"], out["memory"] = peak_memory_mib()
        row["tokens"] = int(feats.shape[0] * feats.shape[1])
        row["rel_l2_repeat"] = rel_l2(feats, first)
        if ref is None:
            ref = feats
        row["rel_l2_vs_fp32"] = rel_l2(feats, ref)
        row["finite"] = bool(np.isfinite(feats).all())
        out["precisions"][precision] = row
        del teacher, net
    return out


def part_cost(sizes: Sizes, deadline: float) -> dict[str, Any]:
    """``wam4d bench cost``'s interleaved timing, then its memory probes while time is left."""
    m = need("cost")
    s = sizes.cost
    cfg = train_config(m, sizes, s["train"], "baseline")
    data = m.synthetic.SyntheticData(**s["data"])

    def build(mode_cfg: Any) -> Any:
        return m.synthetic.synthetic_run(mode_cfg, data, "trace_anything", s["teacher"])

    with tempfile.TemporaryDirectory() as tmp:
        bench = m.configtools.build(m.config.BenchConfig, {**s["bench"], "output": tmp}, "gpu_check bench")
        timing = m.cost.time_modes(cfg, bench, Path(tmp), build)
        memory, notes = {}, []
        for mode in bench.modes:  # one after the other, each alone in memory
            if time.monotonic() > deadline:
                notes.append(f"no memory probe for {mode}: the part's time budget ran out")
                continue
            free_memory()
            memory[mode] = m.cost.memory_probe(cfg, mode, bench.memory_steps, Path(tmp), build)
        free_memory()
    result = m.cost.summarise(timing, memory, cfg, bench)
    result["markdown"] = m.cost.markdown(result)
    result["notes"] = notes + [
        "synthetic episodes; the cached mode reads its features from memory, so its row excludes "
        "the cache's disk reads",
        "memory: the probes ran one after the other in this process, each alone in memory, with "
        "the peak counter reset before it (GPU: allocator peak; CPU: peak RSS), not in fresh "
        "processes as `wam4d bench cost` runs them"]
    return result


PARTS: dict[str, Callable[[Sizes, float], dict[str, Any]]] = {
    "train_step": part_train_step, "trace_anything": part_trace_anything, "cost": part_cost,
    "wan_step": lambda sizes, deadline: part_wan_step(sizes, deadline, need, train_config)}


# ------------------------------------------------------------------ running and reporting

def describe(dry_run: bool) -> dict[str, Any]:
    """device_info plus the tree's git commit (where git and its history are there)."""
    info = device_info(dry_run, SourceTreeFinder(ROOT).dirs.values(), ROOT)
    try:
        info["git_commit"] = need("info").provenance.git_commit()
    except Exception as err:  # noqa: BLE001 - the commit is optional
        info["git_commit"] = f"unknown ({err})"
    return info


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path(os.environ.get("OUT") or "gpu_check_out"),
                   help="where gpu_check.json and gpu_check.md go (default $OUT, else ./gpu_check_out)")
    p.add_argument("--dry-run", action="store_true", help="CPU, tiny sizes, same code paths")
    p.add_argument("--budget", type=float, default=540.0, help="total seconds for all parts")
    p.add_argument("--parts", nargs="+", choices=list(PARTS), default=list(PARTS))
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    use_source_tree()
    try:
        torch = torch_mod()
    except ModuleNotFoundError:
        print("gpu_check: PyTorch is not installed; it is the one package this check needs",
              file=sys.stderr)
        return 2
    if not args.dry_run and not torch.cuda.is_available():
        print("gpu_check: no CUDA device is visible; run with --dry-run for the CPU check",
              file=sys.stderr)
        return 2
    sizes = DRY if args.dry_run else GPU
    if sizes.threads:
        torch.set_num_threads(sizes.threads)
    started = time.time()
    report: dict[str, Any] = {"check": "wam4d gpu_check", "dry_run": args.dry_run,
                              "budget_s": args.budget, "device": describe(args.dry_run),
                              "parts": {}, "modules": {}}

    def record(name: str, entry: dict[str, Any]) -> None:
        report["parts"][name] = entry
        report["wall_s"] = time.time() - started
        report["modules"] = {k: str(getattr(v, "__file__", "")) for k, v in sorted(sys.modules.items())
                             if k == "wam4d" or k.startswith("wam4d.")}
        write_report(args.out, report)
        print(f"gpu_check: {name}: {entry['status']} ({entry['seconds']:.1f} s)"
              + (f": {entry.get('error') or entry.get('note')}" if entry["status"] != "ok" else ""),
              flush=True)
        free_memory()

    funcs = {name: (lambda deadline, f=PARTS[name]: f(sizes, deadline)) for name in PARTS}
    run_parts([n for n in PARTS if n in args.parts], funcs, sizes.budgets, args.budget, record)
    print(f"gpu_check: report in {args.out}/gpu_check.md")
    return 1 if any(e["status"] == "failed" for e in report["parts"].values()) else 0


if __name__ == "__main__":
    sys.exit(main())
