"""What the training loop logs: means over a logging window, peak memory, and Ctrl-C held
while a log line is written (TensorBoard's writer hangs when interrupted mid-write)."""

from __future__ import annotations

import contextlib
import resource
import signal
import threading
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Hold Ctrl-C (SIGINT) until the block has run, then deliver it.

    A KeyboardInterrupt raised inside TensorBoard's writer leaves its background thread
    waiting forever, and the writer's close() then hangs the interrupted run.
    """
    previous = signal.getsignal(signal.SIGINT)
    if threading.current_thread() is not threading.main_thread() or previous in (signal.SIG_IGN, None):
        yield
        return
    caught: list[int] = []
    signal.signal(signal.SIGINT, lambda signum, _frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        signal.raise_signal(signal.SIGINT)  # delivered to whichever handler was in place


def mean_metrics(window: list[dict[str, float]]) -> dict[str, float]:
    """Means over a logging window; a metric measured on some steps only (the
    gradient norms) is averaged over the steps that have it."""
    keys = dict.fromkeys(k for m in window for k in m)
    out = {}
    for k in keys:
        vals = [m[k] for m in window if k in m]
        out[k] = sum(vals) / len(vals)
    out["memory/peak_mb"] = max(m["memory/peak_mb"] for m in window)
    out["time/data_wait_share"] = (sum(m["time/data_wait_s"] for m in window)
                                   / max(1e-9, sum(m["time/step_s"] for m in window)))
    return out


def peak_memory_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
