"""Where a LIBERO-Plus robot-start variant's arm starts: upstream's way against wam4d's.

    .venv/bin/python benchmarks/libero_plus_robot_start.py [--suite libero_spatial] [--task 0]
        [--every 7] [--count 5] [--out runs/libero_plus_robot_start.json]

A robot variant (``..._initstate_N``) builds the scene with robot model
``MountedPandaN``, whose start joints differ from ``MountedPanda``'s. LIBERO-Plus's
evaluation then calls ``set_init_state`` with the original task's recorded scene,
which sets every joint, the arm's included, and re-applies nothing. wam4d sets the
arm to ``MountedPandaN``'s joints after the recorded scene (envs/libero_plus.py:
``LiberoPlusTask._apply_init_state``). For every ``--every``-th robot variant of
the task (``--count`` of them) this prints the joint-space distance (rad) of the
arm from ``MountedPandaN``'s start and from ``MountedPanda``'s, after each way.
Needs the optional extra (`make libero`).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import numpy as np  # noqa: E402

from wam4d.envs import libero_plus as lp  # noqa: E402


def measure(suite: str, task_id: int, name: str, initstate: int) -> dict[str, float]:
    task = lp.LiberoPlusTask(suite, task_id, name, image_size=32, cameras=("agentview",))
    try:
        robot = task.env.env.robots[0]
        joints = robot._ref_joint_pos_indexes
        task.env.reset()
        task.env.set_init_state(task.init_states[0])  # upstream: the recorded scene as it is
        upstream = task.env.env.sim.data.qpos[joints].copy()
        task.reset(0)  # wam4d: the recorded scene, then MountedPandaN's joints
        ours = task.data.qpos[joints].copy()
    finally:
        task.close()
    variant, original = lp._robot_qpos(initstate), lp._robot_qpos(0)
    return {"initstate": initstate, "variant_from_original": float(np.linalg.norm(variant - original)),
            "upstream_from_variant": float(np.linalg.norm(upstream - variant)),
            "upstream_from_original": float(np.linalg.norm(upstream - original)),
            "wam4d_from_variant": float(np.linalg.norm(ours - variant))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--every", type=int, default=7)
    ap.add_argument("--count", type=int, default=5)
    ap.add_argument("--out", default="runs/libero_plus_robot_start.json")
    args = ap.parse_args()
    variants = lp.task_variants(args.suite, args.task)["robot"][:: args.every][: args.count]
    rows = [measure(args.suite, args.task, v.name, v.initstate) for v in variants]
    print("| initstate N | MountedPandaN from MountedPanda | upstream: arm from N | upstream: arm from "
          "MountedPanda | wam4d: arm from N |\n|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['initstate']} | {r['variant_from_original']:.3f} | {r['upstream_from_variant']:.3f} | "
              f"{r['upstream_from_original']:.3f} | {r['wam4d_from_variant']:.3f} |")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"suite": args.suite, "task": args.task, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
