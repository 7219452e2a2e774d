"""benchmarks/gpu_check.py runs from a bare copy of the source tree.

The GPU machine it is prepared for has PyTorch, numpy and OpenCV but neither
wam4d's install nor zarr, lerobot, PyYAML or tqdm; the subprocesses here
recreate that: a copy of the tracked source folders, the editable install's
finder removed and those packages made unimportable (a ``sitecustomize``).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
ABSENT = ("zarr", "lerobot", "yaml", "tqdm", "google_crc32c", "mujoco", "metaworld", "pycolmap",
          "open3d", "scipy", "matplotlib", "tensorboard", "diffusers", "av", "pyarrow",
          "datasets", "huggingface_hub")
PARTS = {"train_step", "trace_anything", "cost", "wan_step"}
# where diffusers is installed, so are its dependencies huggingface_hub, tqdm and PyYAML
WITH_DIFFUSERS = tuple(p for p in ABSENT
                       if p not in ("diffusers", "huggingface_hub", "tqdm", "yaml"))

SITECUSTOMIZE = '''
import os
import sys
from importlib.machinery import PathFinder

ABSENT = set(filter(None, os.environ.get("GPU_CHECK_ABSENT", "").split(",")))


class PathFinderWithout:
    """The path finder, not finding the packages the GPU machine lacks (as if not installed)."""

    @classmethod
    def find_spec(cls, name, path=None, target=None):
        if name.partition(".")[0] in ABSENT:
            return None
        return PathFinder.find_spec(name, path, target)

    @classmethod
    def find_distributions(cls, *args, **kwargs):  # package metadata (diffusers checks its own)
        for dist in PathFinder.find_distributions(*args, **kwargs):
            if (dist.metadata["Name"] or "").lower().replace("-", "_") not in ABSENT:
                yield dist

    @classmethod
    def invalidate_caches(cls):
        PathFinder.invalidate_caches()


# wam4d is not installed there either: drop the editable install's finder
sys.meta_path[:] = [PathFinderWithout if f is PathFinder else f for f in sys.meta_path
                    if "__editable__" not in getattr(f, "__module__", "")]
'''


@pytest.fixture(scope="module")
def bare_tree(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(copy of the source tree, folder holding the sitecustomize)."""
    base = tmp_path_factory.mktemp("gpu_check")
    tree = base / "tree"
    tree.mkdir()
    shutil.copy(REPO / "pyproject.toml", tree)
    dirs = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    for folder in sorted(set(dirs.values()) | {"benchmarks"}):
        shutil.copytree(REPO / folder, tree / folder,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    site = base / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(SITECUSTOMIZE)
    return tree, site


def bare_env(site: Path, absent: tuple[str, ...] = ABSENT) -> dict[str, str]:
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": os.environ.get("HOME", "/tmp"),
           "PYTHONPATH": str(site), "GPU_CHECK_ABSENT": ",".join(absent), "WAM4D_QUIET": "1",
           "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    return env


def run_check(tree: Path, site: Path, out: Path, *args: str,
              absent: tuple[str, ...] = ABSENT) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "benchmarks/gpu_check.py", "--dry-run", "--out", str(out),
                           *args], cwd=tree, env=bare_env(site, absent), capture_output=True,
                          text=True, timeout=400, check=False)


def numbers(value: object) -> list[float]:
    if isinstance(value, bool):
        return []
    if isinstance(value, int | float):
        return [float(value)]
    if isinstance(value, dict):
        return [x for v in value.values() for x in numbers(v)]
    if isinstance(value, list):
        return [x for v in value for x in numbers(v)]
    return []


def test_the_environment_is_bare(bare_tree: tuple[Path, Path]) -> None:
    tree, site = bare_tree
    probe = ("import importlib.util, sys\n"
             "for name in ('yaml', 'zarr', 'tqdm', 'lerobot'):\n"
             "    try:\n        __import__(name)\n        sys.exit(f'{name} imported')\n"
             "    except ModuleNotFoundError:\n        pass\n"
             "try:\n    import wam4d.train\n    sys.exit('wam4d.train imported: ' + wam4d.train.__file__)\n"
             "except ModuleNotFoundError:\n    pass\n")
    res = subprocess.run([sys.executable, "-c", probe], cwd=tree / "benchmarks", env=bare_env(site),
                         capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stderr + res.stdout


def test_dry_run_from_a_bare_copy(bare_tree: tuple[Path, Path], tmp_path: Path) -> None:
    tree, site = bare_tree
    out = tmp_path / "out"
    res = run_check(tree, site, out)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-5000:]
    report = json.loads((out / "gpu_check.json").read_text())
    assert report["dry_run"] is True
    assert set(report["parts"]) == PARTS
    wan = report["parts"].pop("wan_step")  # diffusers is absent here: skipped, saying why
    assert wan["status"] == "skipped" and "diffusers is not installed" in wan["note"]
    for name, entry in report["parts"].items():
        assert entry["status"] == "ok", (name, entry.get("error"), entry.get("traceback"))
        values = numbers(entry["result"])
        assert len(values) > 5, name
        assert all(math.isfinite(v) for v in values), name
    # every wam4d module came from the copy, none from the installed checkout
    modules = report["modules"]
    for name in ("wam4d", "wam4d.train", "wam4d.train.trainer", "wam4d.bench.cost",
                 "wam4d.extract.trace_anything"):
        assert Path(modules[name]).resolve().is_relative_to(tree.resolve()), (name, modules[name])
    assert not any(n.startswith(("wam4d.store.cache", "wam4d.eval")) for n in modules)

    step = report["parts"]["train_step"]["result"]["modes"]
    assert set(step) == {"cached", "online"}
    assert all(all(r["checks"].values()) for r in step.values())
    assert step["online"]["online_vs_cached_rel_l2"] < 1e-2
    ta = report["parts"]["trace_anything"]["result"]["precisions"]
    assert {"fp32", "bf16"} <= set(ta)
    assert ta["fp32"]["rel_l2_vs_fp32"] == 0.0 and 0 < ta["bf16"]["rel_l2_vs_fp32"] < 0.1
    assert all(r["frames_per_s"] > 0 and r["peak_memory_mib"] > 0 for r in ta.values())
    cost = report["parts"]["cost"]["result"]["modes"]
    assert set(cost) == {"baseline", "cached", "online"}
    assert all(m["step_s"]["median"] > 0 and m["memory"]["peak_rss_mb"] > 0 for m in cost.values())
    assert cost["baseline"]["teacher_calls_per_step"] == 0 and cost["online"]["teacher_calls_per_step"] >= 1
    assert cost["cached"]["extra_trainable_mib"] > 0

    md = (out / "gpu_check.md").read_text()
    for line in ("| train_step | ok |", "| trace_anything | ok |", "| cost | ok |",
                 "| wan_step | skipped |", "| bf16 |",
                 "| online |", report["device"]["name"]):
        assert line in md


def test_wan_step_where_diffusers_is_installed(bare_tree: tuple[Path, Path], tmp_path: Path) -> None:
    tree, site = bare_tree
    out = tmp_path / "out"
    res = run_check(tree, site, out, "--parts", "wan_step", absent=WITH_DIFFUSERS)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-5000:]
    report = json.loads((out / "gpu_check.json").read_text())
    entry = report["parts"]["wan_step"]
    assert entry["status"] == "ok", (entry.get("error"), entry.get("traceback"))
    result = entry["result"]
    assert result["tried"] == [{"depth": 3, "outcome": "ran"}]  # the largest dry-run depth fits
    step = result["step"]
    assert step["depth"] == 3 and step["aligned_block"] == "transformer.blocks.2"  # floor(2/3 * 3)
    assert all(step["checks"].values()) and 0 < step["vae_share_of_step"] < 1
    assert result["estimate_gib"]["3"] > result["estimate_gib"]["2"] > 0
    assert all(math.isfinite(v) for v in numbers(step))
    assert not any(n.startswith(("wam4d.store.cache", "wam4d.eval")) for n in report["modules"])
    assert "| 3 | transformer.blocks.2 |" in (out / "gpu_check.md").read_text()


def test_the_wan_depth_is_the_largest_estimated_to_fit() -> None:
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        from gpu_check_wan import choose_depth
    finally:
        sys.path.remove(str(REPO / "benchmarks"))
    need = {30: 85.0, 24: 71.0, 20: 60.0, 8: 25.0}.__getitem__
    assert choose_depth([20, 30, 8, 24], need, 72.0) == [24, 20, 8]  # then smaller ones on OOM
    assert choose_depth([20, 30, 8, 24], need, 200.0) == [30, 24, 20, 8]
    assert choose_depth([20, 30, 8, 24], need, 10.0) == [8]  # none estimated to fit: the smallest


def test_a_missing_package_fails_its_part_only(bare_tree: tuple[Path, Path], tmp_path: Path) -> None:
    tree, site = bare_tree
    out = tmp_path / "out"
    res = run_check(tree, site, out, "--parts", "train_step", "trace_anything",
                    absent=(*ABSENT, "cv2"))
    assert res.returncode == 1, res.stderr[-3000:]
    parts = json.loads((out / "gpu_check.json").read_text())["parts"]
    assert set(parts) == {"train_step", "trace_anything"}
    failed = parts["train_step"]
    assert failed["status"] == "failed"
    assert "'cv2'" in failed["error"] and "wam4d.train" in failed["error"]
    assert "opencv" in failed["error"]
    assert parts["trace_anything"]["status"] == "ok"
    assert "| train_step | failed |" in (out / "gpu_check.md").read_text()


def test_run_parts_skips_records_failures_and_continues() -> None:
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        from gpu_check_run import SkipPart, run_parts
    finally:
        sys.path.remove(str(REPO / "benchmarks"))
    calls: list[str] = []

    def part(name: str, result: dict | Exception):
        def run(deadline: float) -> dict:
            calls.append(name)
            if isinstance(result, Exception):
                raise result
            return dict(result)
        return run

    funcs = {"boom": part("boom", ValueError("broken input")), "ok": part("ok", {"x": 1.5}),
             "checks": part("checks", {"failed_checks": ["loss finite"]}),
             "absent": part("absent", SkipPart("an optional package is not installed")),
             "huge": part("huge", {"x": 1.0})}
    budgets = {"boom": (5.0, 0.0), "ok": (5.0, 0.0), "checks": (5.0, 0.0), "absent": (5.0, 0.0),
               "huge": (5.0, 1e9)}
    records: dict[str, dict] = {}
    run_parts(list(funcs), funcs, budgets, 60.0, lambda name, entry: records.__setitem__(name, entry))
    assert calls == ["boom", "ok", "checks", "absent"]
    assert records["absent"]["status"] == "skipped" and "optional package" in records["absent"]["note"]
    assert records["boom"]["status"] == "failed" and "ValueError: broken input" in records["boom"]["error"]
    assert records["ok"] == {"status": "ok", "seconds": records["ok"]["seconds"], "result": {"x": 1.5}}
    assert records["checks"]["status"] == "failed" and "loss finite" in records["checks"]["error"]
    assert records["huge"]["status"] == "skipped" and "needs at least" in records["huge"]["note"]
