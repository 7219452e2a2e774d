"""A training step on a machine that is not idle: alone, beside other busy processes, two at once.

    .venv/bin/python benchmarks/bench_shared.py [--steps 12] [--out results/bench_shared/bench_shared.json]
        [--policies spin passive spincount:N ...] [--beside alone python torch1 pair]
        [--set train.KEY=VALUE ...]

Each row is the median default-preset ``baseline`` training step (batch 64, threads = usable
cores) of a fresh process, measured in one of these surroundings:

* ``alone``: nothing else runs;
* ``python``: beside one CPU-bound single-threaded pure-Python process;
* ``torch1``: beside a single-threaded torch matrix-product loop;
* ``pair``: beside a second, identical training (both are reported; the slower is kept).

Every surrounding runs under the OpenMP wait policies of ``--policies``: ``spin``, the runtime's
default (torch imported before wam4d can set anything), ``passive``, what ``import wam4d`` sets
before torch loads, and ``spincount:N``, GNU OpenMP spinning N times before it sleeps
(``GOMP_SPINCOUNT``, which overrides the policy; 0 is passive). ``--set train.KEY=VALUE`` changes
the timed configuration (e.g. ``--set train.patch=16``, the v3 recipe's cheaper step, where
passive waits cost more alone: ``results/metaworld_cpu_v3/recipe/README.md``). The slowdown is
each row's step over the same policy's ``alone`` step. Run it on an otherwise idle machine:
the ``load`` column (1-minute load average before each row) shows whether it was.
"""

from __future__ import annotations

import sys

if "--torch-first" in sys.argv:  # the child of a ``spin`` row: torch loads with the runtime's default
    import torch  # noqa: F401

import argparse
import json
import os
import subprocess
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_train import build_inputs, one_mode, run_child  # noqa: E402

BUSY = {
    "python": "import time\nt = time.time()\nwhile True:\n    pass\n",
    "torch1": ("import torch\ntorch.set_num_threads(1)\nx = torch.randn(512, 512)\n"
               "while True:\n    x = (x @ x).tanh()\n"),
}


def child_cmd(args: argparse.Namespace, policy: str, tag: str) -> list[str]:
    cmd = [sys.executable, __file__, "--child", tag, "--dataset", args.dataset, "--cache", args.cache,
           "--work", str(args.work), "--steps", str(args.steps), "--warmup", str(args.warmup)]
    cmd += [f"--set={s}" for s in args.set]
    return cmd + (["--torch-first"] if policy == "spin" else [])


def child_env(policy: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    env.update(WAM4D_QUIET="1", HF_HUB_OFFLINE="1")
    if policy.startswith("spincount:"):  # wam4d still sets PASSIVE; the spin count overrides it
        env["GOMP_SPINCOUNT"] = str(int(policy.split(":", 1)[1]))
    elif policy not in ("spin", "passive"):
        raise SystemExit(f"--policies: unknown policy {policy!r}; use spin, passive or spincount:N")
    return env


def measure(args: argparse.Namespace, policy: str, beside: str) -> dict:
    load = os.getloadavg()[0]
    busy = None
    if beside in BUSY:
        busy = subprocess.Popen([sys.executable, "-c", BUSY[beside]], env=child_env("spin"))
        time.sleep(2)
    try:
        if beside == "pair":
            procs = [subprocess.Popen(child_cmd(args, policy, f"pair{i}"), stdout=subprocess.PIPE,
                                      text=True, env=child_env(policy)) for i in range(2)]
            outs = [p.communicate()[0] for p in procs]
            results = [json.loads([ln for ln in o.splitlines() if ln.startswith("RESULT ")][-1][7:])
                       for o in outs]
            steps = sorted(r["step_s"] for r in results)
            result = {**results[0], "step_s": steps[-1], "both_step_s": steps}
        else:
            # its own environment: this process may have imported wam4d (building the inputs),
            # which set OMP_WAIT_POLICY=PASSIVE here, and a spin row must not inherit that
            result = run_child(child_cmd(args, policy, beside), beside, env=child_env(policy))
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    return {"policy": policy, "beside": beside, "load_before": load, **result}


def main() -> None:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="")
    ap.add_argument("--cache", default="")
    ap.add_argument("--work", default="runs/bench_train")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--policies", nargs="+", default=["spin", "passive"],
                    help="spin, passive and/or spincount:N (GNU OpenMP spins N times, then sleeps)")
    ap.add_argument("--set", action="append", default=[], help="extra --train.KEY=VALUE overrides")
    ap.add_argument("--beside", nargs="+", default=["alone", "python", "torch1", "pair"])
    ap.add_argument("--out", default="results/bench_shared/bench_shared.json")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--torch-first", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.work = Path(args.work)
    args.work.mkdir(parents=True, exist_ok=True)
    if args.child:  # one measured training in this process
        args.mode, args.online_steps = "baseline", 0
        args.set = [f"--train.output={args.work}/run_{args.child}", *args.set]
        row = one_mode(args)
        import wam4d

        row["openmp_waits"] = ("spin (torch loaded first)" if wam4d.LATE_WAIT_POLICY
                               else os.environ["OMP_WAIT_POLICY"])
        if "GOMP_SPINCOUNT" in os.environ:
            row["openmp_waits"] += f", GOMP_SPINCOUNT={os.environ['GOMP_SPINCOUNT']}"
        row["torch_threads"] = __import__("torch").get_num_threads()
        print("RESULT " + json.dumps(row))
        return
    if not (args.dataset and args.cache):
        args.dataset, args.cache = map(str, build_inputs(args.work))
    rows = [measure(args, policy, beside) for policy in args.policies for beside in args.beside]
    alone = {r["policy"]: r["step_s"] for r in rows if r["beside"] == "alone"}
    print(f"{'policy':8} {'beside':7} {'step s':>7} {'slowdown':>9} {'load':>5}")
    for r in rows:
        r["slowdown"] = r["step_s"] / alone[r["policy"]] if r["policy"] in alone else None
        slow = f"{r['slowdown']:8.2f}x" if r["slowdown"] else f"{'':9}"
        print(f"{r['policy']:8} {r['beside']:7} {r['step_s']:7.3f} {slow} {r['load_before']:5.1f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "cpus": os.cpu_count(),
                               "usable_cores": len(os.sched_getaffinity(0))}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
