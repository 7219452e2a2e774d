"""LIBERO costs on one core: env creation, reset, steps/s with and without rendering.

    .venv/bin/python benchmarks/bench_libero.py [--suite libero_spatial] [--task 0]
        [--size 128] [--steps 40] [--renders 20]

Needs the optional extra (`make libero`). For one task it times: creating the
env (BDDL parse, model build, first reset), a seeded reset (hard reset plus the
settling steps), control steps without rendering (physics and controller
only), control steps that render the agent-view and wrist cameras, and the
agent-view render rate alone with shadows off and on. Prints a table and
writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("LP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from wam4d.envs.libero import CAMERAS, LiberoTask  # noqa: E402


def _rate(n: int, fn) -> float:
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return n / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(allow_abbrev=False)
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--renders", type=int, default=20)
    ap.add_argument("--out", default="runs/bench_libero.json")
    args = ap.parse_args()

    start = time.perf_counter()
    task = LiberoTask(args.suite, args.task, image_size=args.size, cameras=CAMERAS)
    row: dict[str, float | int | str] = {"suite": args.suite, "task": args.task, "size": args.size,
                                         "create_s": time.perf_counter() - start}
    start = time.perf_counter()
    task.reset(0)
    row["reset_s"] = time.perf_counter() - start
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.3, 0.3, size=(args.steps, 7))
    it = iter(np.concatenate([actions, actions]))
    task.step(next(it))  # first step compiles robosuite's numba kernels
    row["steps_per_s_physics"] = _rate(args.steps - 1, lambda: task.step(next(it)))

    def render_step() -> None:
        task.step(next(it))
        for cam in CAMERAS:
            task.render(cam)

    task.render("agentview")  # first render creates the GL context
    row["steps_per_s_rendered"] = _rate(args.steps, render_step)
    for shadows in (False, True):
        task.set_shadows(shadows)
        task.render("agentview")
        row[f"render_fps_shadows_{'on' if shadows else 'off'}"] = _rate(
            args.renders, lambda: task.render("agentview"))
    task.close()

    for key, value in row.items():
        print(f"{key:24s} {value:.2f}" if isinstance(value, float) else f"{key:24s} {value}")
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(row, f, indent=2)


if __name__ == "__main__":
    main()
