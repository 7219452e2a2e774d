"""Does a Meta-World policy read the image, or only the state? A sensitivity measurement.

    .venv/bin/python benchmarks/policy_inputs.py CHECKPOINT TASK [--scenes 16] [--expert-steps 0 10]

For each of ``--scenes`` evaluation scenes (seeds 101000+), the scripted expert acts for k
steps (``--expert-steps``; 0 = the scene as reset, where every episode's state is the same
and only the image shows where the object is). The policy is then asked with every scene's
image paired with every scene's state, all from the same noise. Reported per k and action
dimension: the spread of the policy's first action over images with the state fixed, over
states with the image fixed, the expert's own spread over the scenes (what reading the scene
must explain), the correlation of the policy's action with the expert's, and both actions'
means over the scenes with their mean absolute difference (does the policy do what the expert
does at this point of the task, e.g. pull once the hand holds the handle?).

``--dataset ROOT`` asks the same of the training data instead: the first frame of every
demonstration of TASK in the LeRobot dataset at ROOT (a policy that ignores these images
underfits; one that reads them but not the simulator's has a rendering or codec gap).
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def scenes(task: str, n: int, steps: int, camera: str, size: int) -> tuple[np.ndarray, ...]:
    from metaworld.policies import ENV_POLICY_MAP

    from wam4d.envs.metaworld import MetaWorldTask, proprio

    env, expert = MetaWorldTask(task, size, (camera,)), ENV_POLICY_MAP[task]()
    images, states, actions = [], [], []
    for seed in range(101000, 101000 + n):
        obs = env.reset(seed)
        for _ in range(steps):
            obs, _, _ = env.step(np.clip(expert.get_action(obs), -1, 1))
        images.append(env.render(camera))
        states.append(proprio(obs))
        actions.append(np.clip(expert.get_action(obs), -1, 1))
    env.close()
    return np.stack(images), np.stack(states), np.stack(actions)


def dataset_starts(root: str, task: str, camera: str) -> tuple[np.ndarray, ...]:
    """First frame, state and action of every demonstration of ``task`` in a LeRobot dataset."""
    from wam4d.envs.metaworld import instruction
    from wam4d.store.episodes import DatasetSource

    source = DatasetSource(root)
    steps = source.steps(list(range(source.num_episodes)), ("observation.state", "action"))
    picked = [ep for ep, s in steps.items() if s.task == instruction(task) and len(s)]
    if not picked:
        raise SystemExit(f"{root}: no demonstration of {task!r} ({instruction(task)!r})")
    images = np.stack([source.frames(ep, camera, np.array([0]))[0] for ep in picked])
    states = np.stack([steps[ep].values["observation.state"][0] for ep in picked])
    actions = np.stack([steps[ep].values["action"][0] for ep in picked])
    return images, states, actions


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("task")
    ap.add_argument("--scenes", type=int, default=16)
    ap.add_argument("--expert-steps", type=int, nargs="+", default=[0, 10])
    ap.add_argument("--flow-steps", type=int, default=5)
    ap.add_argument("--dataset", default="", help="a LeRobot dataset root: its demonstrations' first frames")
    args = ap.parse_args()
    from wam4d.envs.metaworld import instruction
    from wam4d.models.policy import load_policy

    policy = load_policy(args.checkpoint)
    camera = policy.camera.rsplit(".", 1)[-1]
    rows = []
    for k in [0] if args.dataset else args.expert_steps:
        images, states, expert = (dataset_starts(args.dataset, args.task, policy.camera) if args.dataset
                                  else scenes(args.task, args.scenes, k, camera, policy.dataset_hw[0]))
        n = len(images)
        # grid[i, j]: state of scene i with the image of scene j, one noise for all
        text = [instruction(args.task)] * n
        grid = np.stack([policy.act_batch(images, np.repeat(states[i:i + 1], n, 0), text,
                                          flow_steps=args.flow_steps, seed=[0] * n)[:, 0]
                         for i in range(n)])
        own = grid[np.arange(n), np.arange(n)]
        for d in range(expert.shape[1] - 1):  # the gripper is constant in these tasks' demos
            corr = np.corrcoef(own[:, d], expert[:, d])[0, 1] if own[:, d].std() > 0 else float("nan")
            rows.append({"expert_steps": k, "dim": "xyz"[d], "over_images": float(grid[:, :, d].std(1).mean()),
                         "over_states": float(grid[:, :, d].std(0).mean()),
                         "expert": float(expert[:, d].std()), "corr": float(corr),
                         "policy_mean": float(own[:, d].mean()), "expert_mean": float(expert[:, d].mean()),
                         "abs_error": float(np.abs(own[:, d] - expert[:, d]).mean())})
    print(f"{'k':>3} {'dim':>3} {'SD over images':>15} {'SD over states':>15} {'expert SD':>10} {'corr':>6} "
          f"{'policy mean':>12} {'expert mean':>12} {'|error|':>8}")
    for r in rows:
        print(f"{r['expert_steps']:3d} {r['dim']:>3} {r['over_images']:15.4f} {r['over_states']:15.4f} "
              f"{r['expert']:10.4f} {r['corr']:6.2f} {r['policy_mean']:12.3f} {r['expert_mean']:12.3f} "
              f"{r['abs_error']:8.3f}")
    print(json.dumps({"checkpoint": args.checkpoint, "task": args.task, "rows": rows}))


if __name__ == "__main__":
    main()
