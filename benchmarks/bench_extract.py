"""Benchmark of stage 1 (extract): teacher throughput, job time shares, ranks, accuracy.

Measures, on a collected dataset (``--dataset``; or a small one collected
into ``--work`` when omitted):

1. frames/s of each teacher (oracle, geometric, random) at the dataset's
   resolution on one core (process pinned to one CPU, one thread) -- wall
   clock, and per CPU-second, which other load on the machine barely
   changes -- and the peak memory (tracemalloc) of encoding one clip;
2. the job's share of time in decode / teacher / write (one process);
3. episodes/s of ``wam4d extract`` under torchrun with 1 and 2 ranks (and
   whether both caches are identical);
4. accuracy of the geometric teacher against the oracle over every clip:
   3D end-point error (median, p90; scene units = the first frame's mean
   camera distance) and 2D track error (px), for all and for moving samples,
   next to the static-field baseline.

Usage::

    .venv/bin/python benchmarks/bench_extract.py --dataset runs/default/dataset
    .venv/bin/python benchmarks/bench_extract.py            # collects 4 tasks x 3 demos first
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
VIEW_DEFAULT = "observation.images.corner3"


def one_core() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    import cv2

    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})


def collect_small(work: Path) -> Path:
    from wam4d.collect.job import collect
    from wam4d.config import CollectConfig

    out = work / "dataset"
    if not (out / "meta" / "info.json").exists():
        collect(CollectConfig(output=str(out), tasks=("reach-v3", "button-press-v3", "drawer-open-v3",
                                                      "push-v3"), episodes_per_task=3, workers=2))
    return out


def teacher_throughput(dataset: Path, clip_frames: int, max_clips: int) -> dict:
    """frames/s per teacher on one core, and tracemalloc peak of one clip."""
    from wam4d.extract.clips import read_clip
    from wam4d.extract.job import build_teacher
    from wam4d.extract.teacher import split_clips
    from wam4d.store.episodes import DatasetSource

    src = DatasetSource(dataset)
    key = src.camera_keys[0]
    clips = []
    for ep, n in enumerate(src.episode_lengths):
        for ids in split_clips(n, clip_frames):
            if len(ids) == clip_frames or not clips:
                clips.append((ep, ids))
    clips = clips[:max_clips]
    decoded = [read_clip(src, ep, key, ids, geometry=True) for ep, ids in clips]
    out = {}
    for name in ("random", "oracle", "geometric"):
        teacher = build_teacher(name, {}, has_geometry=True)
        teacher.encode(decoded[0])  # warm-up (imports, allocations)
        t0, c0 = time.perf_counter(), time.process_time()
        frames = 0
        for clip in decoded:
            teacher.encode(clip)
            frames += len(clip)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        tracemalloc.start()
        teacher.encode(decoded[0])
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        out[name] = {"frames": frames, "seconds": round(dt, 2), "frames_per_s": round(frames / dt, 1),
                     "cpu_seconds": round(cpu, 2), "frames_per_cpu_s": round(frames / cpu, 1),
                     "peak_mib_per_clip": round(peak / 2**20, 1), "clip_frames": len(decoded[0])}
        print(f"  {name:10s} {frames / dt:7.1f} frames/s wall, {frames / cpu:7.1f} frames per CPU-second "
              f"(one core, one thread), peak {peak / 2**20:6.1f} MiB per {len(decoded[0])}-frame clip",
              flush=True)
    return out


def job_shares(dataset: Path, work: Path, clip_frames: int) -> dict:
    from wam4d.config import ExtractConfig
    from wam4d.extract.job import extract

    cfg = ExtractConfig(dataset=str(dataset), output=str(work / "cache_shares"), clip_frames=clip_frames)
    s = extract(cfg, overwrite=True)
    busy = sum(s.timings.values())
    shares = {k: round(v / busy, 3) for k, v in s.timings.items()}
    print(f"  job (1 process, geometric): {s.frames} frames in {s.work_seconds:.1f} s "
          f"({s.seconds:.1f} s with start-up); shares {shares}")
    return {"frames": s.frames, "seconds": round(s.work_seconds, 1), "seconds_with_startup": round(s.seconds, 1),
            "frames_per_s": round(s.frames / s.work_seconds, 1), "shares": shares}


def ranks(dataset: Path, work: Path, clip_frames: int) -> dict:
    from wam4d.store.cache import FeatureCache

    out, caches = {}, {}
    env = {**os.environ, "WAM4D_QUIET": "1", "HF_HUB_OFFLINE": "1"}
    env.pop("OMP_NUM_THREADS", None)
    for n in (1, 2):
        cache = work / f"cache_ranks{n}"
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(n),
               "-m", "wam4d.cli", "extract", f"--extract.dataset={dataset}", f"--extract.output={cache}",
               f"--extract.clip_frames={clip_frames}", "--overwrite"]
        t0 = time.perf_counter()
        subprocess.run(cmd, cwd=ROOT, env=env, check=True, capture_output=True, timeout=3600)
        wall = time.perf_counter() - t0
        c = FeatureCache.open(cache)
        caches[n] = c
        out[f"ranks_{n}"] = {"seconds": round(wall, 1), "episodes_per_s": round(c.num_episodes / wall, 3)}
        print(f"  torchrun {n} rank(s): {c.num_episodes} episodes in {wall:.1f} s "
              f"({c.num_episodes / wall:.3f} episodes/s, including start-up)", flush=True)
    a, b = caches[1], caches[2]
    view = a.views[0]
    same = a.fingerprint == b.fingerprint and all(
        np.array_equal(a.read(view, f, ep, a.frame_ids(ep)), b.read(view, f, ep, b.frame_ids(ep)))
        for ep in range(a.num_episodes) for f in a.features(view))
    out["identical"] = bool(same)
    print(f"  1-rank and 2-rank caches identical: {same}")
    return out


def accuracy(dataset: Path, clip_frames: int) -> dict:
    from wam4d.bench.teacher_accuracy import sample_errors, static_field
    from wam4d.extract.clips import read_clip
    from wam4d.extract.geometric import GeometricTeacher
    from wam4d.extract.oracle import OracleTeacher
    from wam4d.extract.teacher import split_clips
    from wam4d.store.episodes import DatasetSource

    src = DatasetSource(dataset)
    key = src.camera_keys[0]
    oracle, geo = OracleTeacher.from_args({}), GeometricTeacher.from_args({"depth": "sidecar"})
    errs: dict[str, list[np.ndarray]] = {}
    for ep, n in enumerate(src.episode_lengths):
        for ids in split_clips(n, clip_frames):
            clip = read_clip(src, ep, key, ids, geometry=True)
            ref = oracle.field(clip)
            for name, est in (("geometric", geo.field(clip)), ("static", static_field(ref))):
                for k, v in sample_errors(est, ref).items():
                    if k != "moving_fraction":
                        errs.setdefault(f"{name}/{k}", []).append(v)
    out = {}
    for k, parts in sorted(errs.items()):
        e = np.concatenate(parts)
        out[k] = {"median": round(float(np.median(e)), 4), "p90": round(float(np.percentile(e, 90)), 4),
                  "count": int(e.size)}
        print(f"  {k:28s} median {out[k]['median']:.4f}  p90 {out[k]['p90']:.4f}  (n={e.size})")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, default=None)
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "bench_extract")
    ap.add_argument("--clip-frames", type=int, default=32)
    ap.add_argument("--max-clips", type=int, default=12, help="clips for the throughput measurement")
    ap.add_argument("--parts", default="ranks,job,accuracy,throughput",
                    help="comma-separated subset of: ranks, job, accuracy, throughput")
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("WAM4D_QUIET", "1")
    args.work.mkdir(parents=True, exist_ok=True)
    dataset = args.dataset or collect_small(args.work)
    parts = set(args.parts.split(","))
    results: dict = {"dataset": str(dataset), "clip_frames": args.clip_frames, "cpus": os.cpu_count(),
                     "load_average_before": os.getloadavg()}
    if "ranks" in parts:
        print("1 vs 2 ranks (torchrun, geometric):", flush=True)
        results["ranks"] = ranks(dataset, args.work, args.clip_frames)
    if "job" in parts:
        print("job time shares:", flush=True)
        results["job"] = job_shares(dataset, args.work, args.clip_frames)
    if "accuracy" in parts:
        print("accuracy, geometric vs oracle (3D in scene units, 2D in px):", flush=True)
        results["accuracy"] = accuracy(dataset, args.clip_frames)
    if "throughput" in parts:
        print("teacher throughput:", flush=True)
        one_core()
        results["throughput"] = teacher_throughput(dataset, args.clip_frames, args.max_clips)
    results["load_average_after"] = os.getloadavg()
    path = args.work / f"results_{'_'.join(sorted(parts))}.json"
    path.write_text(json.dumps(results, indent=2))
    print(f"results: {path}")


if __name__ == "__main__":
    main()
