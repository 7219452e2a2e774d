"""Throughput and memory of the Trace Anything teacher (frames/s per clip length).

Runs ``TraceAnythingTeacher.encode`` exactly as the extraction job does (uint8
frames at dataset resolution in, resize, joint clip forward, float32 features
out) on random frames. Without ``--weights`` the network is randomly
initialised: the cost does not depend on the weights.

    python benchmarks/bench_trace_anything.py --preset tiny --device cpu
    python benchmarks/bench_trace_anything.py --preset full --device cuda \
        --height 256 --width 320 --frames 9 33
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from wam4d.extract.teacher import Clip
from wam4d.extract.trace_anything import TraceAnythingTeacher


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    p.add_argument("--preset", choices=["tiny", "full"], default="tiny")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="cpu")
    p.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto")
    p.add_argument("--height", type=int, default=128, help="teacher input height")
    p.add_argument("--width", type=int, default=160, help="teacher input width")
    p.add_argument("--source", type=int, nargs=2, default=(128, 128), metavar=("H", "W"),
                   help="size of the decoded dataset frames fed to the teacher")
    p.add_argument("--frames", type=int, nargs="+", default=[9, 33], help="clip lengths")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--encoder-batch", type=int, default=16)
    p.add_argument("--weights", default="", help="trace_anything.pt (default: random init)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = default)")
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    return p.parse_args(argv)


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    teacher_args = {"preset": args.preset, "device": args.device, "precision": args.precision,
                    "height": args.height, "width": args.width,
                    "max_frames": max(args.frames), "encoder_batch": args.encoder_batch}
    teacher_args.update({"weights": args.weights} if args.weights else {"init": "random"})
    teacher = TraceAnythingTeacher.from_args(teacher_args)
    t0 = time.perf_counter()
    net = teacher.net
    build_s = time.perf_counter() - t0
    cuda = teacher.device.type == "cuda"
    params = sum(p.numel() for p in net.parameters())
    device_name = torch.cuda.get_device_name(teacher.device) if cuda else platform.processor() or "cpu"
    print(f"trace_anything {args.preset}: {params / 1e6:.2f} M params, device {device_name}, "
          f"precision {teacher.precision}, threads {torch.get_num_threads()}, "
          f"input {args.height}x{args.width}, built in {build_s:.1f} s", flush=True)

    rng = np.random.default_rng(0)
    rows = []
    for n in args.frames:
        frames = rng.integers(0, 256, size=(n, *args.source, 3), dtype=np.uint8)
        clip = Clip(episode=0, camera="bench", frame_ids=np.arange(n), frames=frames)
        for _ in range(args.warmup):
            teacher.encode(clip)
        if cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats(teacher.device)
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            out = teacher.encode(clip)  # returns host arrays: includes the device sync
            times.append(time.perf_counter() - t)
        sec = statistics.median(times)
        row = {"frames": n, "tokens": int(out["dec"].shape[0] * out["dec"].shape[1]),
               "s_per_clip": sec, "frames_per_s": n / sec, "min_s": min(times),
               "peak_rss_mib": peak_rss_mib()}
        if cuda:
            row["peak_gpu_mib"] = torch.cuda.max_memory_allocated(teacher.device) / 2**20
            row["peak_gpu_reserved_mib"] = torch.cuda.max_memory_reserved(teacher.device) / 2**20
        rows.append(row)
        gpu = f", peak GPU {row['peak_gpu_mib']:.0f} MiB" if cuda else ""
        print(f"  {n:3d} frames ({row['tokens']} tokens): {sec:.3f} s/clip, "
              f"{row['frames_per_s']:.1f} frames/s{gpu}, peak RSS {row['peak_rss_mib']:.0f} MiB",
              flush=True)
    if args.json:
        result = {"args": {k: (list(v) if isinstance(v, tuple) else v)
                           for k, v in vars(args).items() if k != "json"},
                  "device": device_name, "precision": teacher.precision, "params": params,
                  "build_s": build_s, "torch": torch.__version__, "results": rows}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
