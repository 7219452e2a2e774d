"""Single-run cost of a ``wam4d compare`` experiment: what one (arm, seed) run spends where.

Trains the WAM for ``--steps`` steps in cached mode (alignment on) and in baseline mode on an
existing dataset + cache, then evaluates the cached run with ``--episodes`` episodes per task
clean and clean + camera, and runs the probe, similarity and video-prediction analyses once.
Records wall time, CPU time (process + finished workers) and the load average of the machine
for each, in a JSON file. Sizes of an experiment follow from these per-unit costs (see the
``notes`` of ``experiments/metaworld_cpu.yaml``).

    python benchmarks/bench_compare.py --dataset runs/measure/dataset \
        --cache runs/measure/cache_geometric --out runs/measure/bench_compare.json
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path


def cpu_seconds() -> float:
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def load() -> list[str]:
    return Path("/proc/loadavg").read_text().split()[:3]


def main() -> None:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True)
    p.add_argument("--cache", required=True, help="a feature cache of the dataset (for cached mode)")
    p.add_argument("--work", default="runs/measure/bench_compare")
    p.add_argument("--out", default="runs/measure/bench_compare.json")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--horizon", type=int, default=150)
    p.add_argument("--preset", default="default")
    args = p.parse_args()

    from wam4d.analysis.run import evaluate as run_analysis
    from wam4d.config import EvalConfig, TrainConfig
    from wam4d.train.trainer import train

    work, out = Path(args.work), Path(args.out)
    res: dict = {"args": vars(args), "load_start": load()}
    for mode in ("cached", "baseline"):
        t, c = time.time(), cpu_seconds()
        run = work / f"train_{mode}"
        train(TrainConfig(dataset=args.dataset, cache=args.cache, output=str(run), mode=mode,
                          preset=args.preset, steps=args.steps, log_every=10, val_every=10**6,
                          ckpt_every=args.steps), overwrite=True)
        logs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        res[f"train_{mode}"] = {"wall_s": time.time() - t, "cpu_s": cpu_seconds() - c,
                                "step_s": [x["time/step_s"] for x in logs], "load": load()}
        print(mode, res[f"train_{mode}"], flush=True)

    def evaluate(name: str, analysis: str, **kw) -> None:
        t, c = time.time(), cpu_seconds()
        cfg = EvalConfig(checkpoint=str(work / "train_cached"), output=str(work / f"eval_{name}"),
                         horizon=args.horizon, videos_per_condition=0, **kw)
        run_analysis(cfg, analysis, overwrite=True)
        eps = [json.loads(x) for f in (work / f"eval_{name}").rglob("episodes.jsonl")
               for x in f.read_text().splitlines()]
        res[name] = {"wall_s": time.time() - t, "cpu_s": cpu_seconds() - c, "episodes": len(eps),
                     "episode_s": [e["seconds"] for e in eps],
                     "policy_s": [e["policy_seconds"] for e in eps], "load": load()}
        print(name, {k: v for k, v in res[name].items() if not k.endswith("_s") or k in ("wall_s", "cpu_s")},
              flush=True)

    evaluate("clean", "suite", episodes_per_task=args.episodes, suite=())
    evaluate("camera", "suite", episodes_per_task=args.episodes, suite=("camera",))
    evaluate("probe", "probe", suite=())
    evaluate("similarity", "similarity", suite=())
    evaluate("videopred", "videopred", videopred_episodes=1, suite=("camera",))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
