"""Benchmark of the alignment head alone: where a cached step's extra time goes.

Times, in CPU seconds of one thread (robust to other load on the machine),
the forward and backward passes of each part of :class:`wam4d.train.align.Aligner`
on random tokens of a run's shapes: P_h, P_z, L_motion, L_dest, and the whole
aligner. The default shapes are the embedded default's (batch 64, 3 frames,
8 x 8 tokens, width 128, geometric-teacher width 56, projectors 128 wide).

Usage::

    .venv/bin/python benchmarks/bench_align.py
    .venv/bin/python benchmarks/bench_align.py --batch 32 --width 384 --variant official_fastwam
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch


def cpu_ms(fn: Callable[[], None], repeats: int) -> float:
    """Median CPU milliseconds of ``fn`` over ``repeats`` calls after two untimed ones."""
    fn()
    fn()
    times = []
    for _ in range(repeats):
        start = time.process_time()
        fn()
        times.append(time.process_time() - start)
    return statistics.median(times) * 1e3


def main() -> None:
    from wam4d.config import AlignConfig
    from wam4d.train.align import Aligner, destination_loss, motion_loss, resolve_options

    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--tokens", type=int, default=64)
    ap.add_argument("--width", type=int, default=128, help="student (WAM) width")
    ap.add_argument("--teacher-dim", type=int, default=56)
    ap.add_argument("--proj", type=int, default=128, help="proj_dim = student_hidden = teacher_hidden")
    ap.add_argument("--variant", default="paper")
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    opts = resolve_options(AlignConfig(variant=args.variant))
    aligner = Aligner(args.width, args.teacher_dim, proj_dim=args.proj, student_hidden=args.proj,
                      teacher_hidden=args.proj, projector_seed=0, options=opts)
    shape = (args.batch, args.frames, args.tokens)
    h0, z = torch.randn(*shape, args.width), torch.randn(*shape, args.teacher_dim)
    hp = aligner.p_h(h0).detach()
    with torch.no_grad():
        zp = aligner.p_z(z)

    def whole() -> None:
        out = aligner(h0.clone().requires_grad_(True), z)
        (out["motion"] + out["dest"]).backward()

    def p_h() -> None:
        aligner.p_h(h0.clone().requires_grad_(True)).sum().backward()

    def p_z() -> None:
        with torch.no_grad():
            aligner.p_z(z)

    def motion() -> None:
        motion_loss(hp.clone().requires_grad_(True), zp, prenorm=opts.prenorm, eps=opts.eps).backward()

    def dest() -> None:
        destination_loss(hp.clone().requires_grad_(True), zp, opts).backward()

    print(f"tokens {args.batch} x {args.frames} x {args.tokens}, width {args.width}, teacher {args.teacher_dim}, "
          f"projectors {args.proj}, variant {args.variant}; CPU ms of one thread (median of {args.repeats})")
    for name, fn in (("aligner (forward + backward)", whole), ("P_h", p_h), ("P_z", p_z),
                     ("L_motion", motion), ("L_dest", dest)):
        print(f"  {name:30s} {cpu_ms(fn, args.repeats):8.2f}")


if __name__ == "__main__":
    main()
