"""Training cost of a small ``wan`` against ``wam_dit`` at equal trainable parameters (CPU),
with the frozen VAE's latents encoded per batch and once (``store.latents``).

    .venv/bin/python benchmarks/bench_wan.py [--dataset D --cache C] [--steps 4] [--batch 16]
        [--rows wam_dit wan wan_latents]

Rows, each in its own process (peak RSS is its own), all in cached mode on the
same dataset and geometric-teacher cache, one trainer step per measurement:

- ``wam_dit``: the default preset (width 128, depth 4; 64 px, patch 8, 2 future
  frames 8 apart: 64 tokens per frame);
- ``wan``: a diffusers Wan transformer sized to the same trainable parameters
  (4 blocks of 3 x 48, FFN 672, action head width 128) on a residual Wan2.2-layout
  VAE (16 channels, 16x space, 4x time) at 128 px, transformer patch 1: 8 x 8 = 64
  tokens per latent frame; 4 future frames 4 apart (the same 16-frame window) make
  2 latent frames;
- ``wan_latents``: ``wan`` with ``store.latents: true`` (the VAE's window latents
  encoded before the first step, the time that takes reported apart).

Without ``--dataset``/``--cache`` the inputs of ``bench_train.py`` are built
under ``--work`` first (2 tasks x 4 episodes at 128 px, geometric teacher).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("WAM4D_QUIET", "1")

WAN_ARGS = {"init": "random",
            "transformer": {"num_layers": 4, "num_attention_heads": 3, "attention_head_dim": 48,
                            "ffn_dim": 672, "text_dim": 144, "freq_dim": 64, "patch_size": [1, 1, 1]},
            "vae": {"base_dim": 16, "z_dim": 16},
            "action_head": {"width": 128, "depth": 2, "heads": 2}}
ROWS = {
    "wam_dit": ["--train.backbone=wam_dit", "--train.preset=default", "--train.image_size=64",
                "--train.patch=8", "--train.future_frames=2", "--train.frame_stride=8"],
    "wan": ["--train.backbone=wan", f"--train.backbone_args={json.dumps(WAN_ARGS)}",
            "--train.image_size=128", "--train.patch=16", "--train.future_frames=4",
            "--train.frame_stride=4"],
}
ROWS["wan_latents"] = [*ROWS["wan"], "--store.latents=true"]


def one_row(args: argparse.Namespace) -> dict:
    from wam4d.config import load_pipeline
    from wam4d.train.trainer import Trainer

    name = args.row
    overrides = ["--train.mode=cached", f"--train.dataset={args.dataset}", f"--train.cache={args.cache}",
                 f"--train.output={args.work}/run_{name}", f"--train.steps={args.warmup + args.steps}",
                 f"--train.batch_size={args.batch}", "--train.action_chunk=8", "--train.val_every=100000",
                 "--train.ckpt_every=100000", "--train.threads=1", "--train.num_workers=0",
                 f"--store.latents_dir={args.work}/latents", *ROWS[name]]
    cfg = load_pipeline(None, overrides)
    t0 = time.perf_counter()
    trainer = Trainer(cfg.train, overwrite=True, store=cfg.store)
    setup_s = time.perf_counter() - t0
    for _ in range(args.warmup):
        trainer.step()
    ms = [trainer.step() for _ in range(args.steps)]
    step_s = statistics.median(m["time/step_s"] for m in ms)
    model = trainer.model
    frozen = sum(p.numel() for p in model.parameters() if not p.requires_grad)
    rows, cols = model.cfg.grid  # video tokens: (current + future (latent) frames) x grid
    tokens = (model.video_noise_shape[0] + 1) * rows * cols
    return {"row": name, "backbone": cfg.train.backbone, "batch": cfg.train.batch_size,
            "model_hw": list(trainer.parts.hw), "video_tokens": int(tokens),
            "trainable_M": sum(p.numel() for p in model.parameters() if p.requires_grad) / 1e6,
            "frozen_M": frozen / 1e6, "setup_s": setup_s, "steps": args.steps, "step_s": step_s,
            "samples_per_s": cfg.train.batch_size / step_s,
            "peak_rss_mb": max(m["memory/peak_mb"] for m in ms), "loadavg_1m": os.getloadavg()[0]}


def main() -> None:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="")
    ap.add_argument("--cache", default="")
    ap.add_argument("--work", default="runs/bench_wan")
    ap.add_argument("--rows", nargs="+", choices=list(ROWS), default=list(ROWS))
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--row", help=argparse.SUPPRESS)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    if args.row:  # the child process: one row
        print("RESULT " + json.dumps(one_row(args)))
        return
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_train import build_inputs, run_child

    if not (args.dataset and args.cache):
        args.dataset, args.cache = map(str, build_inputs(work))
    rows = []
    for name in args.rows:
        cmd = [sys.executable, __file__, "--row", name, "--dataset", args.dataset, "--cache",
               args.cache, "--work", str(work), "--warmup", str(args.warmup), "--steps",
               str(args.steps), "--batch", str(args.batch)]
        rows.append(run_child(cmd, name))
    print(f"{'row':12} {'trainable M':>11} {'frozen M':>8} {'tokens':>6} {'step s':>7} "
          f"{'samples/s':>9} {'setup s':>7} {'peak MiB':>8} {'load':>5}")
    for r in rows:
        print(f"{r['row']:12} {r['trainable_M']:11.2f} {r['frozen_M']:8.2f} {r['video_tokens']:6d} "
              f"{r['step_s']:7.3f} {r['samples_per_s']:9.1f} {r['setup_s']:7.1f} "
              f"{r['peak_rss_mb']:8.0f} {r['loadavg_1m']:5.1f}")
    out = Path(args.out or work / "bench_wan.json")
    out.write_text(json.dumps(rows, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
