"""Throughput and memory of the Trace Anything teacher (frames/s per clip length).

Runs ``TraceAnythingTeacher.encode`` exactly as the extraction job does (uint8
frames at dataset resolution in, resize, joint clip forward, float32 features
out) on random frames. Without ``--weights`` the network is randomly
initialised: the cost does not depend on the weights.

``--deviation`` measures precision instead of time: the relative L2 distance
``||f - f_fp32|| / ||f_fp32||`` of the ``official`` (attention in bf16) and
``bf16`` (whole network under autocast) features from fp32 ones, same weights,
same clips.

    python benchmarks/bench_trace_anything.py --preset tiny --device cpu
    python benchmarks/bench_trace_anything.py --preset full --device cuda \
        --height 256 --width 320 --frames 9 33
    python benchmarks/bench_trace_anything.py --preset tiny --deviation --frames 8 40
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
    p.add_argument("--precision", choices=["auto", "fp32", "official", "bf16"], default="auto")
    p.add_argument("--pixel-range", type=float, nargs=2, default=(-1.0, 1.0), metavar=("LOW", "HIGH"))
    p.add_argument("--deviation", action="store_true",
                   help="measure official and bf16 features against fp32 instead of timing")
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


def relative_l2(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm((a - b).ravel()) / np.linalg.norm(b.ravel()))


def random_clip(frames: int, source: tuple[int, int], rng: np.random.Generator) -> Clip:
    """A clip of uniformly random uint8 frames of size ``source`` (the features' cost and
    precision do not depend on the content)."""
    pixels = rng.integers(0, 256, size=(frames, *source, 3), dtype=np.uint8)
    return Clip(episode=0, camera="bench", frame_ids=np.arange(frames), frames=pixels)


def deviation(args: argparse.Namespace, teacher_args: dict) -> int:
    """Relative L2 of official and bf16 features from fp32 ones, per clip length."""
    teachers = {p: TraceAnythingTeacher.from_args({**teacher_args, "precision": p})
                for p in ("fp32", "official", "bf16")}
    print(f"trace_anything {args.preset} (random init: {not args.weights}), device "
          f"{teachers['fp32'].device}, input {args.height}x{args.width}, pixels "
          f"{teachers['fp32'].pixels}; relative L2 from fp32", flush=True)
    rng = np.random.default_rng(0)
    rows = []
    for n in args.frames:
        clip = random_clip(n, args.source, rng)
        out = {p: t.encode(clip)["dec"] for p, t in teachers.items()}
        row = {"frames": n, **{f"{p}_rel_l2": relative_l2(out[p], out["fp32"]) for p in ("official", "bf16")},
               **{f"{p}_max_abs": float(np.abs(out[p] - out["fp32"]).max()) for p in ("official", "bf16")}}
        rows.append(row)
        print(f"  {n:3d} frames: official {row['official_rel_l2']:.2e} (max abs "
              f"{row['official_max_abs']:.3f}), bf16 {row['bf16_rel_l2']:.2e} (max abs "
              f"{row['bf16_max_abs']:.3f})", flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"args": {k: (list(v) if isinstance(v, tuple) else v)
                                                  for k, v in vars(args).items() if k != "json"},
                                         "torch": torch.__version__, "deviation": rows},
                                        indent=2, default=str))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    teacher_args = {"preset": args.preset, "device": args.device, "precision": args.precision,
                    "height": args.height, "width": args.width,
                    "pixel_range": list(args.pixel_range), "encoder_batch": args.encoder_batch}
    teacher_args.update({"weights": args.weights} if args.weights else {"init": "random"})
    if args.deviation:
        return deviation(args, teacher_args)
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
        clip = random_clip(n, args.source, rng)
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
