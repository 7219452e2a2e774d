"""Rollout loop overhead (steps/s vs raw MuJoCo step + render), and evaluation throughput.

    .venv/bin/python benchmarks/bench_eval.py [--checkpoint RUN_DIR] [--steps 300] [--rounds 3]
    .venv/bin/python benchmarks/bench_eval.py --batch-envs 1 4 8 16 --checkpoint RUN_DIR \
        [--eval-tasks T ...] [--episodes-per-task 5] [--workers 0] [--horizon 200]
    .venv/bin/python benchmarks/bench_eval.py --policy-batches 1 4 8 16 --checkpoint RUN_DIR

Throughput (``--batch-envs``): the clean condition of ``wam4d eval`` on the checkpoint
(or ``--expert``), once per ``eval.batch_envs`` value, each into a fresh folder: episodes
per minute of wall time (policy loading and simulator start-up included, as a user
sees them), the success rate, and whether every episode's success and length equal the
first value's. Measure on an idle machine: the figures of a loaded one are not comparable.

In one process (evaluation runs one such process per core), per task:

* ``raw``: ``env.step`` + one upright render per step, nothing else;
* ``loop``: the evaluation loop (:func:`wam4d.eval.rollout.run_episode`) with a
  policy that returns a zero action chunk instantly, so its cost is the loop's
  own (perturbation wrapper, proprio, chunk queue, progress tracking);
* ``loop+noise`` / ``loop+background``: the same under a perturbation;
* ``checkpoint`` (with ``--checkpoint``): the trained policy; its inference time
  (measured inside the loop) is reported and subtracted for the overhead figure.

Overhead = 1 - (loop steps/s excluding policy time) / (raw steps/s). Because
whole-loop rates are noisy on a shared machine, the loop's own bookkeeping is
also timed against an environment whose step and render cost nothing
(``loop_bookkeeping_us`` per step; ``bookkeeping_share`` = that time over the
raw step+render time). Prints a table and writes JSON (``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from wam4d.envs.metaworld import MetaWorldTask  # noqa: E402
from wam4d.eval.perturb import PerturbedTask, build  # noqa: E402
from wam4d.eval.rollout import Settings, run_episode  # noqa: E402


class ZeroPolicy:
    """Returns a zero action chunk at no cost (isolates the loop's own cost)."""

    def act(self, image: np.ndarray, state: np.ndarray, instruction: str, **_: object) -> np.ndarray:
        return np.zeros((8, 4), np.float32)


class NullEnv:
    """An environment whose step and render cost nothing: times the loop's bookkeeping alone."""

    instruction, max_steps, fps = "reach the goal position", 10**9, 80

    def __init__(self, size: int):
        self.image = np.zeros((size, size, 3), np.uint8)
        self.obs = np.zeros(39)
        self.info = {"success": 0.0, "near_object": 0.0, "obj_to_target": 1.0, "truncated": False}

    def reset(self, seed: int) -> np.ndarray:
        return self.obs

    def render(self, camera: str) -> np.ndarray:
        return self.image

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, dict]:
        return self.obs, 0.0, self.info

    def describe(self) -> list:
        return []


def bookkeeping_us(size: int, steps: int = 20000) -> float:
    """Microseconds per step the loop spends outside env step, render and the policy."""
    settings = Settings("corner3", size, horizon=steps, execute_steps=4, flow_steps=10)
    rec = run_episode(NullEnv(size), ZeroPolicy(), "reach-v3", 0, settings).record
    return 1e6 * (rec["seconds"] - rec["policy_seconds"]) / rec["length"]


def raw_rate(task: MetaWorldTask, steps: int, cam: str, horizon: int = 200) -> float:
    """Steps/s of step + render in episodes of ``horizon`` (resets not timed)."""
    done, wall = 0, 0.0
    while done < steps:
        task.reset(done)
        start = time.perf_counter()
        for _ in range(min(horizon, steps - done)):
            task.step(np.zeros(4))
            task.render(cam)
            done += 1
        wall += time.perf_counter() - start
    return done / wall


def loop_rate(task: MetaWorldTask, policy: object, steps: int, cam: str, size: int,
              perturbation: str = "") -> tuple[float, float, float]:
    """(steps/s, steps/s without policy time, policy share) over episodes of ``steps`` total."""
    env = PerturbedTask(task, [build(perturbation, 3)] if perturbation else [])
    settings = Settings(cam, size, horizon=min(steps, 200), execute_steps=4, flow_steps=10)
    n, wall, pol, seed = 0, 0.0, 0.0, 1000
    while n < steps:
        rec = run_episode(env, policy, task.task, seed, settings).record
        wall += rec["seconds"]  # the stepping loop; resets are timed by neither side
        pol += rec["policy_seconds"]
        n += rec["length"]
        seed += 1
    return n / wall, n / (wall - pol), pol / wall


def throughput(args: argparse.Namespace) -> None:
    """Episodes per minute of ``wam4d eval``'s clean condition at each ``--batch-envs`` value."""
    import tempfile
    from pathlib import Path

    from wam4d.config import EvalConfig
    from wam4d.eval.analyses import rollouts
    from wam4d.eval.rollout import read_episodes
    from wam4d.eval.runner import prepare

    base = dict(policy="expert" if args.expert else "checkpoint", checkpoint=args.checkpoint,
                benchmark=args.benchmark, tasks=tuple(args.eval_tasks), workers=args.workers,
                episodes_per_task=args.episodes_per_task, horizon=args.horizon, perturbations=(),
                videos_per_condition=0)
    rows, first = [], None
    with tempfile.TemporaryDirectory(prefix="bench_eval_") as tmp:
        for k in args.batch_envs:
            out = Path(tmp) / f"k{k}"
            start = time.perf_counter()
            ctx = prepare(EvalConfig(**base, batch_envs=k, output=str(out)))
            rollouts(ctx, resume=False, overwrite=False)
            wall = time.perf_counter() - start
            eps = {(r["task"], r["episode"]): (r["success"], r["length"])
                   for r in read_episodes(out / "rollouts" / ctx.model / "clean")}
            first = eps if first is None else first
            rows.append({"batch_envs": k, "episodes": len(eps), "wall_s": round(wall, 1),
                         "episodes_per_min": round(60 * len(eps) / wall, 2),
                         "success_rate": sum(s for s, _ in eps.values()) / len(eps),
                         "same_outcomes_as_first": eps == first})
    print("| K | episodes | wall (s) | episodes / min | success | same outcomes as K = "
          f"{args.batch_envs[0]} |\n|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['batch_envs']} | {r['episodes']} | {r['wall_s']} | {r['episodes_per_min']} | "
              f"{100 * r['success_rate']:.1f} % | {r['same_outcomes_as_first']} |")
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump({"throughput": rows, "config": base, "cpu_count": os.cpu_count(),
                   "load_average": os.getloadavg()}, fh, indent=2)
    print(f"wrote {args.out}")


def policy_batches(args: argparse.Namespace) -> None:
    """Seconds per batched policy call and per observation, at each ``--policy-batches`` size
    and 10 and 5 flow steps (one torch thread, as in a rollout worker; median of 5 calls)."""
    import torch

    from wam4d.models.policy import load_policy

    torch.set_num_threads(1)
    policy = load_policy(args.checkpoint)
    rng = np.random.default_rng(0)
    rows = []
    for flow in (10, 5):
        for b in args.policy_batches:
            images = rng.integers(0, 256, (b, *policy.dataset_hw, 3), dtype=np.uint8)
            states = np.zeros((b, policy.state_dim), np.float32)
            texts, seeds = ["open the drawer"] * b, list(range(b))
            policy.act_batch(images, states, texts, flow_steps=flow, seed=seeds)  # warm-up
            times = []
            for _ in range(5):
                start = time.perf_counter()
                policy.act_batch(images, states, texts, flow_steps=flow, seed=seeds)
                times.append(time.perf_counter() - start)
            call = float(np.median(times))
            rows.append({"flow_steps": flow, "batch": b, "s_per_call": round(call, 4),
                         "s_per_observation": round(call / b, 4)})
            print(f"flow {flow:2d}  batch {b:3d}  {call:.4f} s/call  {call / b:.4f} s/observation")
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump({"policy_batches": rows, "checkpoint": args.checkpoint, "load_average": os.getloadavg()},
                  fh, indent=2)
    print(f"wrote {args.out}")


def main() -> None:
    ap = argparse.ArgumentParser(allow_abbrev=False)
    ap.add_argument("--policy-batches", type=int, nargs="+", default=[],
                    help="time one batched policy call of --checkpoint at these batch sizes instead")
    ap.add_argument("--batch-envs", type=int, nargs="+", default=[],
                    help="measure evaluation throughput at these eval.batch_envs values instead")
    ap.add_argument("--expert", action="store_true", help="throughput of the scripted expert")
    ap.add_argument("--benchmark", default="", help="throughput: eval.benchmark (with --expert)")
    ap.add_argument("--eval-tasks", nargs="*", default=[], help="throughput: eval.tasks")
    ap.add_argument("--episodes-per-task", type=int, default=5)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--horizon", type=int, default=200)
    ap.add_argument("--tasks", nargs="+", default=["reach-v3", "push-v3"])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--checkpoint", default="")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default="runs/bench_eval.json")
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    if args.batch_envs:
        throughput(args)
        return
    if args.policy_batches:
        policy_batches(args)
        return
    import torch

    torch.set_num_threads(1)
    policy = None
    if args.checkpoint:
        from wam4d.models.policy import load_policy

        policy = load_policy(args.checkpoint)
        args.size = int(policy.dataset_hw[0])
    cam = "corner3"
    rows = []
    for name in args.tasks:
        task = MetaWorldTask(name, args.size, (cam,))
        task.reset(0)
        task.render(cam)  # create the renderer outside the timings
        best: dict[str, tuple[float, float, float]] = {}
        for _ in range(args.rounds):  # interleaved rounds, best of each (robust to other load)
            runs = {"raw": (raw_rate(task, args.steps, cam), 0.0, 0.0)}
            for label, pert in (("loop", ""), ("loop+noise", "noise"), ("loop+background", "background")):
                runs[label] = loop_rate(task, ZeroPolicy(), args.steps, cam, args.size, pert)
            if policy is not None:
                runs["checkpoint"] = loop_rate(task, policy, args.steps, cam, args.size)
            for k, v in runs.items():
                if k not in best or v[0] > best[k][0]:
                    best[k] = v
        raw = best["raw"][0]
        book = min(bookkeeping_us(args.size) for _ in range(args.rounds))
        row = {"task": name, "size": args.size, "raw_steps_s": raw, "loop_bookkeeping_us": book,
               "bookkeeping_share": book * 1e-6 * raw}
        for label in ("loop", "loop+noise", "loop+background"):
            row[f"{label}_steps_s"] = best[label][0]
            row[f"{label}_overhead"] = 1 - best[label][0] / raw
        if policy is not None:
            rate, no_policy, share = best["checkpoint"]
            row.update(checkpoint_steps_s=rate, checkpoint_steps_s_excl_policy=no_policy,
                       checkpoint_policy_share=share, checkpoint_overhead=1 - no_policy / raw)
        task.close()
        rows.append(row)
    cols = [k for k in rows[0] if k not in ("task", "size")]
    print(f"{'task':12s} " + " ".join(f"{c:>22s}" for c in cols))
    for r in rows:
        print(f"{r['task']:12s} " + " ".join(f"{r[c]:22.3f}" for c in cols))
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump({"rows": rows, "steps": args.steps, "checkpoint": args.checkpoint,
                   "cpu_count": os.cpu_count()}, fh, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
