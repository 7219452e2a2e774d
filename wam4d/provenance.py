"""Provenance written next to every stage's output: config, versions, host, git."""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import json
import os
import platform
import socket
import subprocess
import uuid
from pathlib import Path
from typing import Any

from wam4d.configtools import to_dict

_PACKAGES = ("wam4d", "torch", "lerobot", "zarr", "numpy", "mujoco", "metaworld",
             "opencv-python-headless", "pycolmap", "open3d", "diffusers")


def package_versions() -> dict[str, str]:
    out = {}
    for name in _PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def git_commit() -> str:
    here = Path(__file__).resolve().parent
    try:
        res = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                             text=True, timeout=5, check=False)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    commit = res.stdout.strip() or "unknown"
    return commit + ("-dirty" if dirty.stdout.strip() else "")


def environment() -> dict[str, Any]:
    return {
        "time_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "git_commit": git_commit(),
        "packages": package_versions(),
    }


def _proc_field(path: str, name: str) -> str:
    """The value of the first ``name: value`` line of a /proc file ('' where there is none)."""
    try:
        for line in Path(path).read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == name:
                return value.strip()
    except OSError:
        pass
    return ""


def host_hardware() -> dict[str, Any]:
    """CPU model, cores (all, and those this process may use) and RAM of this machine."""
    hw: dict[str, Any] = {"cpu_model": _proc_field("/proc/cpuinfo", "model name") or platform.processor()
                          or platform.machine(), "cores": os.cpu_count()}
    family = _proc_field("/proc/cpuinfo", "cpu family")
    if family:  # one model name covers several generations here; floats differ across them
        hw["cpu_family"] = family
    flags = _proc_field("/proc/cpuinfo", "flags").split()
    if flags:  # whether bf16 products run natively (train.precision=bf16 is emulated without)
        hw["cpu_bf16"] = "avx512_bf16" in flags or "amx_bf16" in flags
    if hasattr(os, "sched_getaffinity"):
        hw["usable_cores"] = len(os.sched_getaffinity(0))
    mem = _proc_field("/proc/meminfo", "MemTotal").split()
    if mem:
        hw["ram_gib"] = round(int(mem[0]) / 2**20, 1)
    return hw


def describe_hardware(hw: dict[str, Any]) -> str:
    """One readable line from a recorded hardware dict (older records name fewer fields)."""
    cpu = hw.get("cpu_model") or hw.get("cpu") or "unknown CPU"
    if hw.get("cpu_family"):
        cpu += f" (family {hw['cpu_family']}" + (", bf16 instructions" if hw.get("cpu_bf16") else "") + ")"
    cores = hw.get("cores")
    parts = [f"{cpu}, {cores} cores" if cores else cpu]
    if hw.get("usable_cores") not in (None, cores):
        parts[-1] += f" ({hw['usable_cores']} usable)"
    if hw.get("torch_threads"):
        parts.append(f"{hw['torch_threads']} torch threads")
    if hw.get("ram_gib"):
        parts.append(f"{hw['ram_gib']:g} GiB RAM")
    gpu = hw.get("gpu")
    parts.append(f"GPU {gpu}" + (f" ({hw['gpu_gib']:g} GiB)" if hw.get("gpu_gib") else "") if gpu else "no GPU")
    return "; ".join(parts)


def _tmp_name(path: Path) -> Path:
    """A temporary name beside ``path`` of this process alone (concurrent writers never share one)."""
    return path.with_name(f"{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.partial")


def write_resolved_config(out_dir: str | Path, stage: str, section: Any,
                          extra: dict[str, Any] | None = None, *, path: str | Path | None = None) -> Path:
    """Write ``<out_dir>/<stage>_config.yaml`` (or ``path``) with the section and provenance."""
    import yaml

    path = Path(out_dir) / f"{stage}_config.yaml" if path is None else Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"stage": stage, "config": to_dict(section), "environment": environment()}
    if extra:
        doc.update(to_dict(extra))
    tmp = _tmp_name(path)
    tmp.write_text(yaml.safe_dump(doc, sort_keys=False))
    tmp.replace(path)
    return path


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """``obj`` (its plain form, :func:`~wam4d.configtools.to_dict`) as indented JSON at ``path``,
    atomically (:func:`write_text_atomic`)."""
    write_text_atomic(path, json.dumps(to_dict(obj), indent=2, sort_keys=False))


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary name beside it, synced, then renamed: a
    reader sees the old file or the whole new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_name(path)
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
