"""Training cost per mode (baseline / cached / online) at the default preset on this machine.

    .venv/bin/python benchmarks/bench_train.py [--dataset D --cache C] [--steps 8]
        [--online-steps 2] [--modes baseline cached online] [--set train.KEY=VALUE ...]
        [--compile MODE]

Each mode runs in its own process (so peak memory is its own): a few warm-up
steps, then timed steps of the one trainer step (``--compile``: with the objective under
``torch.compile`` in that mode, compiled during the warm-up). Reported per mode: median
step time, steps/s, samples/s, data-wait share, time getting alignment
targets (the teacher, online), teacher calls per step, peak RSS. Without
``--dataset``/``--cache`` a small dataset (2 tasks x 4 episodes, 128 px) and its
geometric-teacher cache (32-frame clips) are built under ``--work`` first.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("WAM4D_QUIET", "1")


def build_inputs(work: Path) -> tuple[Path, Path]:
    from wam4d.collect.job import collect
    from wam4d.config import CollectConfig, ExtractConfig
    from wam4d.extract.job import extract

    dataset, cache = work / "dataset", work / "cache"
    if not (dataset / "meta" / "info.json").exists():
        collect(CollectConfig(output=str(dataset), tasks=("reach-v3", "button-press-v3"),
                              episodes_per_task=4, image_size=128))
    extract(ExtractConfig(dataset=str(dataset), output=str(cache), teacher="geometric"),
            resume=cache.exists())
    return dataset, cache


def run_child(cmd: list[str], name: str, env: dict[str, str] | None = None) -> dict:
    """Run one measurement in a fresh process (``env``: its environment, else this one's); its
    result is the last ``RESULT {json}`` line."""
    res = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env)
    line = [ln for ln in res.stdout.splitlines() if ln.startswith("RESULT ")]
    if res.returncode or not line:
        sys.exit(f"{name} failed:\n{res.stderr[-3000:]}")
    return json.loads(line[-1][7:])


def one_mode(args: argparse.Namespace) -> dict:
    from wam4d.config import load_pipeline
    from wam4d.train.trainer import Trainer

    steps = args.online_steps if args.mode == "online" else args.steps
    overrides = [f"--train.mode={args.mode}", f"--train.dataset={args.dataset}",
                 f"--train.cache={args.cache}", f"--train.output={args.work}/run_{args.mode}",
                 f"--train.steps={args.warmup + steps}", "--train.val_every=100000",
                 "--train.ckpt_every=100000",
                 *(x if x.startswith("--") else f"--{x}" for x in args.set)]
    cfg = load_pipeline(None, overrides).train
    trainer = Trainer(cfg, overwrite=True)
    if args.compile:
        import torch

        trainer.forward = torch.compile(trainer.net, mode=args.compile)
    for _ in range(args.warmup):
        trainer.step()
    ms = [trainer.step() for _ in range(steps)]
    step_s = statistics.median(m["time/step_s"] for m in ms)
    total = sum(m["time/step_s"] for m in ms)
    return {"mode": args.mode, "preset": cfg.preset, "batch": cfg.batch_size,
            "tokens": trainer.model.num_tokens, "params_M": sum(p.numel() for p in trainer.model.parameters()) / 1e6,
            "align_params_M": (sum(p.numel() for p in trainer.objective.aligner.p_h.parameters()) / 1e6
                               if trainer.objective.aligner is not None else 0.0),
            "steps": steps, "step_s": step_s, "steps_per_s": 1 / step_s,
            "samples_per_s": cfg.batch_size * cfg.grad_accum / step_s,
            "data_wait_share": sum(m["time/data_wait_s"] for m in ms) / total,
            "targets_share": sum(m["time/targets_s"] for m in ms) / total,
            "teacher_calls_per_step": statistics.mean(m["teacher_calls"] for m in ms),
            "peak_rss_mb": max(m["memory/peak_mb"] for m in ms), "threads": cfg.threads,
            "workers": cfg.num_workers, "compile": args.compile or "eager",
            "precision": cfg.precision, "loadavg_1m": os.getloadavg()[0]}


def main() -> None:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="")
    ap.add_argument("--cache", default="")
    ap.add_argument("--work", default="runs/bench_train")
    ap.add_argument("--modes", nargs="+", default=["baseline", "cached", "online"])
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--online-steps", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], help="extra --train.KEY=VALUE overrides")
    ap.add_argument("--compile", default="", help="time the step under torch.compile in this mode "
                    "(default, reduce-overhead, max-autotune-no-cudagraphs)")
    ap.add_argument("--mode", help=argparse.SUPPRESS)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    if args.mode:  # the child process: one mode
        print("RESULT " + json.dumps(one_mode(args)))
        return
    if not (args.dataset and args.cache):
        args.dataset, args.cache = map(str, build_inputs(work))
    rows = []
    for mode in args.modes:
        cmd = [sys.executable, __file__, "--mode", mode, "--dataset", args.dataset, "--cache",
               args.cache, "--work", str(work), "--warmup", str(args.warmup), "--steps",
               str(args.steps), "--online-steps", str(args.online_steps), "--compile", args.compile]
        for s in args.set:
            cmd.append(f"--set={s}")
        rows.append(run_child(cmd, mode))
    print(f"{'mode':9} {'step s':>8} {'steps/s':>8} {'samples/s':>10} {'data wait':>10} "
          f"{'targets':>8} {'teacher/step':>12} {'peak MiB':>9} {'load':>5}")
    for r in rows:
        print(f"{r['mode']:9} {r['step_s']:8.3f} {r['steps_per_s']:8.2f} {r['samples_per_s']:10.1f} "
              f"{r['data_wait_share']:10.1%} {r['targets_share']:8.1%} {r['teacher_calls_per_step']:12.1f} "
              f"{r['peak_rss_mb']:9.0f} {r['loadavg_1m']:5.1f}")
    r0 = rows[0]
    print(f"preset {r0['preset']}, batch {r0['batch']}, {r0['tokens']} tokens, "
          f"{r0['params_M']:.2f} M params (+{max(r['align_params_M'] for r in rows):.2f} M P_h)")
    out = Path(args.out or work / "bench_train.json")
    out.write_text(json.dumps(rows, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
