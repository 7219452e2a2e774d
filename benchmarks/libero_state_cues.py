"""Where does a LIBERO policy leave its demonstration, and which state column moves it there?

    .venv/bin/python benchmarks/libero_state_cues.py CHECKPOINT DATASET [--episodes 0 50] [--steps 60]

For each demonstration in ``--episodes`` (episode indices of the LeRobot dataset at DATASET, a
``wam4d collect --collect.benchmark=libero`` output), the simulator is reset to the scene the
demonstration started in (its recorded seed, sampled placement) and the policy acts in closed
loop as ``wam4d eval`` runs it (5 flow steps, 4 actions per chunk, clipped). At every decision
it prints the policy's state beside the demonstration's at the same step, each column's gap in
training standard deviations, and both first actions: where the two part, and which columns
had drifted by then.

Then, on the demonstration's own frames and states, every state column is moved by one
training SD in turn and the change of the first action (position and gripper) is reported
beside the change from showing the frame 4 steps earlier: a policy that reads a column more
than its image, in a column the expert never commands (the orientation, with an expert that
holds it), takes its cue from the controller's wobble, i.e. from its own past actions.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

EXECUTE, FLOW = 4, 5


def rounded(x: np.ndarray) -> list[float]:
    return [round(float(v), 2) for v in x]


def closed_loop(policy, task, steps, demo_states, demo_actions, instruction, sd) -> list[dict]:
    """Policy rollout from the demonstration's scene, compared decision by decision."""
    state, rows, queue = task.proprio(), [], []
    for t in range(steps):
        if not queue:
            image = task.render(policy.camera.rsplit(".", 1)[-1])
            queue = list(policy.act(image, state, instruction, flow_steps=FLOW, seed=t)[:EXECUTE])
            if t < len(demo_states):
                gap = (state - demo_states[t]) / sd
                rows.append({"t": t, "gap_sd": rounded(gap), "policy_action": rounded(queue[0]),
                             "demo_action": rounded(demo_actions[t])})
        state, _, info = task.step(np.clip(queue.pop(0), -1.0, 1.0))
        if info["success"]:
            rows.append({"t": t, "success": True})
            break
    return rows


def column_sensitivity(policy, frames, states, instruction, sd) -> dict[str, list[float]]:
    """Mean |change| of the first action (xyz, gripper) per state column moved by one SD, and
    for the image 4 steps earlier."""
    ts = np.arange(EXECUTE, len(states), 4)
    n, keep = len(ts), [0, 1, 2, -1]

    def first(images, st):
        return policy.act_batch(images, st, [instruction] * n, flow_steps=FLOW, seed=[0] * n)[:, 0, keep]

    base = first(frames[ts], states[ts])
    out = {"image_4_steps_earlier": float(np.abs(first(frames[ts - EXECUTE], states[ts]) - base).mean())}
    for c in range(states.shape[1]):
        moved = states[ts].copy()
        moved[:, c] += sd[c]
        out[f"state[{c}] + 1 SD"] = float(np.abs(first(frames[ts], moved) - base).mean())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("dataset")
    ap.add_argument("--episodes", type=int, nargs="+", default=[0])
    ap.add_argument("--steps", type=int, default=60)
    args = ap.parse_args()
    from wam4d.envs.libero import LiberoTask
    from wam4d.models.policy import load_policy
    from wam4d.store.episodes import DatasetSource

    policy, source = load_policy(args.checkpoint), DatasetSource(args.dataset)
    collect = json.loads((Path(args.dataset) / "meta" / "wam4d_collect.json").read_text())
    all_steps = source.steps(list(range(source.num_episodes)), ("observation.state",))
    sd = np.concatenate([s.values["observation.state"] for s in all_steps.values()]).std(0) + 1e-6
    report = {"checkpoint": args.checkpoint, "state_sd": [round(float(v), 4) for v in sd], "episodes": []}
    for ep in args.episodes:
        info = collect["episodes"][ep]
        steps = source.steps([ep], ("observation.state", "action"))[ep]
        states, actions = steps.values["observation.state"], steps.values["action"]
        suite, task_id = info["task"].split("/")
        task = LiberoTask(suite, int(task_id), image_size=collect["image_size"],
                          cameras=(policy.camera.rsplit(".", 1)[-1],))
        task.reset(info["seed"], scene=collect["demo_scenes"])
        rows = closed_loop(policy, task, args.steps, states, actions, steps.task, sd)
        task.close()
        frames = source.frames(ep, policy.camera, np.arange(len(states)))
        sens = column_sensitivity(policy, frames, states, steps.task, sd)
        report["episodes"].append({"episode": ep, "seed": info["seed"], "closed_loop": rows,
                                   "sensitivity": sens})
        print(f"episode {ep} ({info['task']}, seed {info['seed']}): closed loop against the demonstration")
        for r in rows:
            if r.get("success"):
                print(f"  success at step {r['t']}")
                continue
            print(f"  t={r['t']:3d} gap (SD) {r['gap_sd']}  policy {r['policy_action']}  demo {r['demo_action']}")
        print("  mean |change| of the first action (xyz, gripper):")
        for k, v in sens.items():
            print(f"    {k:24s} {v:.3f}")
    print(json.dumps(report))


if __name__ == "__main__":
    main()
