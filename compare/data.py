"""The data of a comparison, as kept in ``<results_dir>/data``.

:func:`harvest` copies what a finished step produced (episode outcomes,
probe / similarity / video-prediction summaries, training curves) out of the
work folder into small CSV / JSON files; :func:`load_results` reads them back
for the report. The report is built from this folder alone, so it can be
rebuilt (and checked) from the kept files without the work folder.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wam4d.provenance import write_json_atomic

AVERAGE = "average"  # the perturbed-average pseudo condition
RUN_DIR = "per_run"  # not "runs": that name is git-ignored everywhere in this repository
# The file each kind of run step leaves in ``<data>/per_run/<run>``.
KEPT_FILES = {"train": "train.json", "suite": "suite.csv", "probe": "probe.json",
              "similarity": "similarity.json", "videopred": "videopred.csv"}
SUITE_COLUMNS = ("condition", "task", "episode", "seed", "success", "progress", "length")
VIDEO_COLUMNS = ("condition", "task", "episode", "seed", "psnr", "ssim", "pairs",
                 "copy_psnr", "copy_ssim", "mean_psnr", "mean_ssim")


def data_dir(plan: Any) -> Path:
    return Path(plan.exp.results_dir) / "data"


def _write_csv(path: Path, columns: tuple[str, ...], rows: list[dict[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _episodes(root: Path, n: int) -> list[dict[str, Any]]:
    from wam4d.eval.rollout import read_episodes

    out = []
    for cond in sorted(p for p in root.iterdir() if p.is_dir()):
        out += [e for e in read_episodes(cond) if e["episode"] < n]
    return sorted(out, key=lambda e: (e["condition"], e["task"], e["episode"]))


def harvest(plan: Any, step: Any, state: dict[str, Any]) -> None:
    """Copy the results of a finished ``step`` into the data folder."""
    data = data_dir(plan)
    run = f"{step.arm}-s{step.seed}" if step.arm else ""
    out = data / RUN_DIR / run
    known = (Path(plan.dataset) / "meta" / "info.json").exists()
    if step.kind == "collect" or (known and not (data / "dataset.json").exists()):
        _harvest_dataset(plan, data)
    if step.kind == "extract":
        _harvest_cache(step, data)
    elif step.kind == "train":
        _harvest_train(step, out)
    elif step.kind == "suite":
        rows = [{**e, "success": int(bool(e["success"]))}
                for e in _episodes(Path(step.output), step.grow["episodes_per_task"])]
        _write_csv(out / KEPT_FILES["suite"], SUITE_COLUMNS, rows)
    elif step.kind == "videopred":
        rows = []
        for e in _episodes(Path(step.output), step.grow["videopred_episodes"]):
            v = e.get("videopred") or {}
            pairs = int(sum(v.get("pairs", [])))
            row = {**e, "pairs": pairs}
            for prefix in ("", "copy_", "mean_"):  # the model, then its trivial baselines
                for metric in ("psnr", "ssim"):
                    total = v.get(f"{prefix}{metric}_sum")
                    row[prefix + metric] = sum(total) / pairs if pairs and total is not None else ""
            rows.append(row)
        _write_csv(out / KEPT_FILES["videopred"], VIDEO_COLUMNS, rows)
    elif step.kind in ("probe", "similarity"):
        summary = json.loads((Path(step.output) / "summary.json").read_text())
        if step.kind == "probe":
            for r in summary.get("probes", {}).values():
                r.pop("loss_curve", None)
        write_json_atomic(out / KEPT_FILES[step.kind], summary)
    manifest_path = data / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    manifest[step.key] = step.fingerprint
    write_json_atomic(manifest_path, manifest)
    keys = {s.key for s in plan.steps}
    write_json_atomic(data / "state.json", {
        "command": state.get("command", ""),
        "steps": {k: v for k, v in state["steps"].items() if k in keys}})


def _harvest_dataset(plan: Any, data: Path) -> None:
    from wam4d.store.dataset_meta import read_collect_provenance

    root = Path(plan.dataset)
    info = json.loads((root / "meta" / "info.json").read_text())
    prov = read_collect_provenance(root) or {}
    per_task: dict[str, int] = {}
    for ep in prov.get("episodes", []):
        per_task[ep["task"]] = per_task.get(ep["task"], 0) + 1
    write_json_atomic(data / "dataset.json", {
        "root": str(root), "episodes": info.get("total_episodes"), "frames": info.get("total_frames"),
        "fps": info.get("fps"), "tasks": prov.get("tasks", []), "episodes_per_task": per_task,
        "image_size": prov.get("image_size"), "cameras": list(prov.get("cameras", {})),
        "codec": prov.get("codec"), "failed_attempts": prov.get("failed_attempts", {}),
        "collect_seconds": prov.get("collect_seconds")})


def _harvest_cache(step: Any, data: Path) -> None:
    from wam4d.store.cache import FeatureCache
    from wam4d.store.layout import EXTRACT_SUMMARY, record_path

    cache = FeatureCache.open(step.output)
    summary_path = record_path(step.output, EXTRACT_SUMMARY)
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    view = cache.views[0]
    write_json_atomic(data / "caches" / f"{Path(step.output).name}.json", {
        "teacher": (cache.provenance or {}).get("teacher"), "fingerprint": cache.fingerprint,
        "views": list(cache.views), "features": cache.features(view), "grid": list(cache.grid(view)),
        "episodes": cache.num_episodes, "frames": summary.get("frames"),
        "seconds": summary.get("seconds")})


def _harvest_train(step: Any, out: Path) -> None:
    from wam4d.provenance import host_hardware

    run = Path(step.output)
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
    keep = ("loss/total", "loss/latent", "loss/action", "loss/motion", "loss/dest", "val/total",
            "val/latent", "val/action", "time/step_s", "samples_per_s", "grad/main", "grad/motion",
            "grad/dest", "grad/align_ratio", "align/motion_moving")
    curve = [{"step": m["step"], **{k: m[k] for k in keep if k in m}} for m in lines]
    final = curve[-1] if curve else {}
    val = [c for c in curve if "val/total" in c]
    write_json_atomic(out / KEPT_FILES["train"], {
        "steps": step.section.steps, "mode": step.section.mode, "final": final,
        "last_val": val[-1] if val else {}, "curve": curve,
        "host": host_hardware()})  # harvested as the step finishes: the machine it trained on


@dataclass
class Results:
    """Everything the report reads, per run (``arm-s<seed>``)."""

    dataset: dict[str, Any]
    caches: dict[str, dict[str, Any]]
    state: dict[str, Any]
    suite: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    videopred: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    probe: dict[str, dict[str, Any]] = field(default_factory=dict)
    similarity: dict[str, dict[str, Any]] = field(default_factory=dict)
    train: dict[str, dict[str, Any]] = field(default_factory=dict)


def _typed(row: dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = dict(row)
    for k in ("episode", "seed", "length", "pairs", "success"):
        if k in out and out[k] != "":
            out[k] = int(out[k])
    for k in ("progress", "psnr", "ssim", "copy_psnr", "copy_ssim", "mean_psnr", "mean_ssim"):
        if k in out:
            out[k] = float(out[k]) if out[k] != "" else float("nan")
    if "psnr" in out and "copy_psnr" in out:
        # the model's PSNR minus copying the current frame on the same frame pairs: in closed
        # loop each arm visits its own states, so raw PSNR differences between arms mix the
        # model with how hard its own trajectories are to predict
        out["psnr_margin"] = out["psnr"] - out["copy_psnr"]
    return out


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The typed rows of one kept CSV (suite.csv or videopred.csv)."""
    return [_typed(r) for r in _read_csv(path)]


def load_results(plan: Any, done: set[str]) -> Results:
    """Data of the finished steps in ``done`` (data of unfinished or stale steps is ignored)."""
    data = data_dir(plan)
    manifest_path = data / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}

    def ok(step: Any) -> bool:
        return step.key in done and manifest.get(step.key) == step.fingerprint

    ds_path = data / "dataset.json"
    res = Results(json.loads(ds_path.read_text()) if ds_path.exists() else {}, {}, {})
    for step in plan.steps:
        if not ok(step):
            continue
        run = data / RUN_DIR / f"{step.arm}-s{step.seed}"
        name = f"{step.arm}-s{step.seed}"
        if step.kind == "extract":
            p = data / "caches" / f"{Path(step.output).name}.json"
            if p.exists():
                res.caches[Path(step.output).name] = json.loads(p.read_text())
        elif step.kind == "suite":
            res.suite[name] = read_rows(run / KEPT_FILES["suite"])
        elif step.kind == "videopred":
            res.videopred[name] = read_rows(run / KEPT_FILES["videopred"])
        elif step.kind in ("probe", "similarity", "train"):
            getattr(res, step.kind)[name] = json.loads((run / KEPT_FILES[step.kind]).read_text())
    return res


def outcome_matrix(runs: dict[str, list[dict[str, Any]]], arm: str, seeds: list[int], condition: str,
                   value: str, units: list[tuple[str, int]]) -> np.ndarray:
    """[seeds, units] values of ``arm`` for ``condition`` (NaN where an episode is missing)."""
    out = np.full((len(seeds), len(units)), np.nan)
    index = {u: j for j, u in enumerate(units)}
    for i, s in enumerate(seeds):
        for r in runs.get(f"{arm}-s{s}", []):
            j = index.get((r["task"], r["episode"]))
            if r["condition"] == condition and j is not None:
                out[i, j] = float(r[value])
    return out


def units_of(runs: dict[str, list[dict[str, Any]]], names: list[str], condition: str) -> list[tuple[str, int]]:
    """(task, episode) pairs present in every run of ``names`` for ``condition``."""
    common: set[tuple[str, int]] | None = None
    for n in names:
        have = {(r["task"], r["episode"]) for r in runs.get(n, []) if r["condition"] == condition}
        common = have if common is None else common & have
    return sorted(common or set())


__all__ = ["Results", "data_dir", "harvest", "load_results", "outcome_matrix", "read_rows", "units_of"]


def video_value(res: Results) -> str:
    """The per-episode video value arms are compared on: the margin over copying the current
    frame (``psnr_margin``) when every kept episode has it, else (data kept before the
    baselines were recorded) raw PSNR."""
    rows = [r for runs in res.videopred.values() for r in runs if r.get("pairs")]
    ok = bool(rows) and all(not math.isnan(float(r.get("psnr_margin", "nan"))) for r in rows)
    return "psnr_margin" if ok else "psnr"
