"""Running ``gpu_check``'s parts within their budgets, measuring helpers, and the report.

Imports nothing beyond the standard library at import time (torch and numpy when
used), so that ``benchmarks/gpu_check.py`` can say clearly what is missing.
"""

from __future__ import annotations

import gc
import hashlib
import json
import math
import os
import platform
import time
import traceback
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

# ------------------------------------------------------------------ measuring helpers


def torch_mod() -> Any:
    import torch

    return torch


def sync() -> None:
    torch = torch_mod()
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def free_memory() -> None:
    """Collect garbage, return cached GPU blocks and restart the GPU peak counter."""
    gc.collect()
    torch = torch_mod()
    if torch.cuda.is_available():
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()


def peak_memory_mib() -> tuple[float, str]:
    """The GPU allocator's peak since the last reset, or this process's peak RSS on CPU."""
    torch = torch_mod()
    if torch.cuda.is_available():
        return torch.cuda.max_memory_allocated() / 2**20, "cuda max_memory_allocated"
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "process peak RSS"


def rel_l2(a: Any, b: Any) -> float:
    """||a - b|| / ||b|| in float64."""
    import numpy as np

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(float(np.linalg.norm(b)), 1e-30))


def all_finite(tensors: Iterable[Any]) -> bool:
    torch = torch_mod()
    return all(bool(torch.isfinite(t.detach()).all()) for t in tensors)


# ------------------------------------------------------------------ running the parts


class SkipPart(Exception):
    """Raised by a part that cannot run here for a reason that is no failure (an optional
    package missing); the part is recorded as skipped with the message as its note."""



def run_parts(names: list[str], funcs: dict[str, Callable[[float], dict[str, Any]]],
              budgets: dict[str, tuple[float, float]], total_s: float,
              record: Callable[[str, dict[str, Any]], None]) -> None:
    """Run each part with a deadline (its budget in seconds, cut to what the total has left).

    ``budgets[name] = (seconds, minimum)``: a part with less than ``minimum``
    seconds of the total left is skipped with a note, and so is a part raising
    :class:`SkipPart`. Any other exception, or a part
    returning ``failed_checks``, records the part as failed; the next one runs.
    """
    end = time.monotonic() + total_s
    for name in names:
        budget, minimum = budgets[name]
        left = end - time.monotonic()
        if left < minimum:
            record(name, {"status": "skipped", "seconds": 0.0,
                          "note": f"{max(left, 0):.0f} s of the {total_s:.0f} s total budget left, "
                                  f"the part needs at least {minimum:.0f} s"})
            continue
        t0 = time.monotonic()
        try:
            result = funcs[name](t0 + min(budget, left))
        except SkipPart as why:
            record(name, {"status": "skipped", "seconds": time.monotonic() - t0, "note": str(why)})
            continue
        except Exception as err:  # noqa: BLE001 - recorded, and the next part runs
            record(name, {"status": "failed", "seconds": time.monotonic() - t0,
                          "error": f"{type(err).__name__}: {err}",
                          "traceback": traceback.format_exc()[-3000:]})
            continue
        failed = result.pop("failed_checks", [])
        entry: dict[str, Any] = {"status": "failed" if failed else "ok",
                                 "seconds": time.monotonic() - t0, "result": result}
        if failed:
            entry["error"] = "failed checks: " + "; ".join(failed)
        record(name, entry)


# ------------------------------------------------------------------ the report


def device_info(dry_run: bool, package_dirs: Iterable[Path], root: Path) -> dict[str, Any]:
    """The machine, versions and an identity of the source tree."""
    torch = torch_mod()
    info: dict[str, Any] = {"python": platform.python_version(), "torch": torch.__version__,
                            "cuda": torch.version.cuda, "platform": platform.platform(),
                            "cpu_count": os.cpu_count(),
                            "source_digest": source_digest(root, package_dirs)}
    if torch.cuda.is_available() and not dry_run:
        props = torch.cuda.get_device_properties(0)
        info.update(name=torch.cuda.get_device_name(0), memory_mib=props.total_memory / 2**20,
                    capability=f"{props.major}.{props.minor}", cudnn=torch.backends.cudnn.version())
    else:
        info.update(name=f"cpu ({platform.processor() or platform.machine()})")
    info["slug"] = "-".join("".join(c if c.isalnum() else " " for c in info["name"].lower()).split())
    return info


def source_digest(root: Path, package_dirs: Iterable[Path]) -> str:
    """sha256 (16 hex) over pyproject.toml and the package folders' .py files: names the tree
    where no git history travelled with it."""
    h = hashlib.sha256((root / "pyproject.toml").read_bytes())
    for folder in sorted(set(package_dirs)):
        for path in sorted(folder.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:16]


def write_report(out: Path, report: dict[str, Any]) -> None:
    """``gpu_check.json`` (atomically replaced) and ``gpu_check.md``."""
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "gpu_check.json.partial"
    tmp.write_text(json.dumps(report, indent=2, default=str))
    tmp.replace(out / "gpu_check.json")
    (out / "gpu_check.md").write_text(markdown(report))


def _num(value: Any, fmt: str = ".4g") -> str:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return "-" if value is None else str(value)
    return format(value, fmt) if math.isfinite(value) else str(value)


def markdown(report: dict[str, Any]) -> str:
    dev = report["device"]
    mem = f", {dev['memory_mib'] / 1024:.1f} GiB" if "memory_mib" in dev else ""
    lines = [f"# wam4d GPU check: {dev['name']}{' (dry run)' if report['dry_run'] else ''}", "",
             f"Device {dev['name']}{mem}; torch {dev['torch']} (CUDA {dev['cuda']}), Python "
             f"{dev['python']}; commit {dev.get('git_commit', 'unknown')}, source digest "
             f"{dev['source_digest']}; wall {_num(report.get('wall_s'), '.0f')} s of a "
             f"{_num(report['budget_s'], '.0f')} s budget.", "",
             "| part | status | seconds | note |", "|---|---|---|---|"]
    for name, entry in report["parts"].items():
        note = (entry.get("error") or entry.get("note") or "").replace("|", "/").replace("\n", " ")
        lines.append(f"| {name} | {entry['status']} | {_num(entry['seconds'], '.1f')} | {note[:300]} |")
    parts = {k: v["result"] for k, v in report["parts"].items() if "result" in v}
    if "train_step" in parts:
        lines += ["", "## train_step (tiny WAM, tiny Trace Anything, bf16 autocast)", "",
                  "| mode | device | autocast | loss/total | grad_norm | grad/align_ratio | "
                  "online vs cached rel L2 | checks |", "|---|---|---|---|---|---|---|---|"]
        for mode, r in parts["train_step"]["modes"].items():
            bad = [k for k, ok in r["checks"].items() if not ok]
            lines.append(f"| {mode} | {r['device']} | {r['autocast']} | {_num(r.get('loss/total'))} | "
                         f"{_num(r.get('grad_norm'))} | {_num(r.get('grad/align_ratio'))} | "
                         f"{_num(r.get('online_vs_cached_rel_l2'), '.2e')} | "
                         f"{'all pass' if not bad else 'FAIL: ' + ', '.join(bad)} |")
    if "trace_anything" in parts:
        ta = parts["trace_anything"]
        a = ta["args"]
        lines += ["", f"## trace_anything ({a['preset']}, random init, {a['max_frames']} frames at "
                  f"{a['height']} x {a['width']})", "",
                  f"| precision | frames/s | s / clip | peak memory (MiB, {ta.get('memory', '-')}) | "
                  "rel L2 vs fp32 | rel L2 repeat | build (s) |", "|---|---|---|---|---|---|---|"]
        for prec, r in ta["precisions"].items():
            if "skipped" in r:
                lines.append(f"| {prec} | {r['skipped']} | | | | | |")
                continue
            lines.append(f"| {prec} | {_num(r['frames_per_s'], '.1f')} | {_num(r['s_per_clip'], '.3f')} | "
                         f"{_num(r['peak_memory_mib'], '.0f')} | {_num(r['rel_l2_vs_fp32'], '.2e')} | "
                         f"{_num(r['rel_l2_repeat'], '.2e')} | {_num(r['build_s'], '.1f')} |")
        lines.append(f"\nOffered precisions: {', '.join(ta['offered'])}; TF32: {ta['tf32']}.")
    if "cost" in parts:
        lines += ["", "## cost (`wam4d bench cost` on synthetic episodes)", "",
                  parts["cost"]["markdown"].rstrip(), ""]
        lines += [f"- {note}" for note in parts["cost"].get("notes", [])]
    if "wan_step" in parts:
        from gpu_check_wan import markdown as wan_markdown

        lines += wan_markdown(parts["wan_step"], _num)
    return "\n".join(lines) + "\n"
