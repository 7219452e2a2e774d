"""Collection throughput on one core: demos per hour and rendered frames per second.

    .venv/bin/python benchmarks/bench_collect.py [--episodes 3] [--size 128]

Runs in one process (collection runs one such process per core), for each
default task: the expert rollout with RGB only, with RGB + sidecar (depth,
segmentation), and the raw RGB render rate. Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

from wam4d.collect.job import quiet_libraries  # noqa: E402
from wam4d.collect.metaworld import record  # noqa: E402
from wam4d.config import DEFAULT_TASKS, CollectConfig  # noqa: E402
from wam4d.envs.metaworld import MetaWorldTask  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(allow_abbrev=False)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--out", default="runs/bench_collect.json")
    args = ap.parse_args()
    quiet_libraries()
    rows = []
    for task_name in DEFAULT_TASKS:
        task = MetaWorldTask(task_name, args.size, ("corner3",))
        row = {"task": task_name}
        for sidecar in (False, True):
            cfg = CollectConfig(tasks=(task_name,), image_size=args.size, sidecar=sidecar)
            frames, start = 0, time.perf_counter()
            for seed in range(args.episodes):
                frames += record(task, seed, cfg).length
            sec = time.perf_counter() - start
            tag = "sidecar" if sidecar else "rgb"
            row[f"{tag}_frames_per_s"] = frames / sec
            row[f"{tag}_demos_per_hour"] = args.episodes / sec * 3600
        task.reset(0)
        start = time.perf_counter()
        for _ in range(100):
            task.render("corner3")
        row["render_rgb_fps"] = 100 / (time.perf_counter() - start)
        task.close()
        rows.append(row)
        print(f"{task_name:18s} render {row['render_rgb_fps']:6.1f} fps | rgb-only "
              f"{row['rgb_frames_per_s']:5.1f} frames/s {row['rgb_demos_per_hour']:6.0f} demos/h | "
              f"with sidecar {row['sidecar_frames_per_s']:5.1f} frames/s "
              f"{row['sidecar_demos_per_hour']:6.0f} demos/h", flush=True)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump({"size": args.size, "episodes_per_task": args.episodes, "rows": rows,
                   "load_avg": os.getloadavg()}, fh, indent=2)


if __name__ == "__main__":
    main()
