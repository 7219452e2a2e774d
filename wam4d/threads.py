"""A fixed thread count for arithmetic whose numbers must not depend on the process's.

Matrix products and reductions are split over threads by every pool a teacher
may use: numpy's OpenBLAS, torch's intra-op pool and its BLAS, OpenMP, OpenCV.
How a sum is split decides its rounding, and on some CPUs (AMD EPYC, measured:
13 of 47,104 cached values one float16 step apart) a float32 result then
differs with the thread count. Inside :func:`fixed_threads` every one of those
pools runs the same number of threads, whatever ``OMP_NUM_THREADS``, the core
count or the number of ranks, so the same inputs give the same bits on one
machine. Another CPU may still round differently (other SIMD kernels): across
machines the promise is equality to the stored precision, not bit for bit.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any


def thread_counts() -> dict[str, Any]:
    """The thread counts of the pools :func:`fixed_threads` sets, as the process sees them now."""
    import cv2
    import torch
    from threadpoolctl import threadpool_info

    return {"torch": torch.get_num_threads(), "opencv": cv2.getNumThreads(),
            "native": sorted({(p["user_api"], p["internal_api"], p["num_threads"])
                              for p in threadpool_info()})}


@contextmanager
def fixed_threads(n: int) -> Iterator[None]:
    """Run the enclosed code with ``n`` threads in torch, BLAS/OpenMP and OpenCV; restore after."""
    if n < 1:
        raise ValueError(f"fixed_threads: n must be >= 1, got {n}")
    import cv2
    import torch
    from threadpoolctl import threadpool_limits

    torch_before, cv_before = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(n)
    cv2.setNumThreads(n)
    try:
        with threadpool_limits(limits=n):
            yield
    finally:
        torch.set_num_threads(torch_before)
        cv2.setNumThreads(cv_before)


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, as taskset or a container sets it)."""
    import os

    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def wait_policy_warning() -> str | None:
    """Why this process's OpenMP threads may spin beside other jobs, or None when they sleep.

    ``wam4d/__init__`` sets ``OMP_WAIT_POLICY=PASSIVE`` before torch loads; a script that
    imported torch first, or a user's ``OMP_WAIT_POLICY=ACTIVE``, keeps spinning waits.
    """
    import os

    import wam4d

    policy = os.environ.get("OMP_WAIT_POLICY", "").upper()
    if wam4d.LATE_WAIT_POLICY:
        return ("torch was imported before wam4d, so its OpenMP threads spin while they wait and "
                "this job slows 10x or more beside another busy process; import wam4d first or "
                "set OMP_WAIT_POLICY=PASSIVE (results/bench_shared)")
    if policy not in ("PASSIVE", "FALSE"):
        return (f"OMP_WAIT_POLICY={policy}: OpenMP threads spin while they wait, and this job slows "
                "10x or more beside another busy process (results/bench_shared)")
    return None
