"""The rollout worker processes, with the policy in each of them or in this process.

Every worker takes jobs from one shared queue and runs them in lockstep on its
``eval.batch_envs`` slots (:func:`wam4d.eval.worker.lockstep`), sending each
record back as its episode ends. Where the policy runs (``Settings.policy_host``):

- ``worker``: each worker loads its own copy (one torch thread) and answers its
  own slots;
- ``main``: the workers hold environments only; their batched call
  (:class:`RemotePolicy`) sends the observations here, where one
  ``policy.act_batch`` answers every worker that is waiting (all of them, or
  those that asked within :data:`GATHER_S` of the last message). This is how one
  GPU serves many simulators. Rows keep their episode's seed, so outcomes are
  those of the ``worker`` mode up to the float rounding of a larger batch.
"""

from __future__ import annotations

import multiprocessing as mp
import pickle
from collections.abc import Iterator
from queue import Empty
from typing import Any

import numpy as np

from wam4d.eval import worker
from wam4d.eval.episode import Settings
from wam4d.eval.policies import PolicySpec

# How long this process waits for further workers' observations before answering those it
# holds (seconds): a worker that is building a scene must not hold up the others.
GATHER_S = 0.02


class RemotePolicy:
    """The main process's policy as an environment worker sees it (``policy_host: main``)."""

    def __init__(self, index: int, asks: Any, answers: Any) -> None:
        self.index, self.asks, self.answers = index, asks, answers

    def act_batch(self, images: np.ndarray, states: np.ndarray, instructions: list[str], *,
                  flow_steps: int, seed: list[int]) -> np.ndarray:
        self.asks.put(("ask", self.index, (np.asarray(images), np.asarray(states), list(instructions),
                                           int(flow_steps), [int(s) for s in seed])))
        return self.answers.get()

    def act(self, image: np.ndarray, state: np.ndarray, instruction: str, *, flow_steps: int = 10,
            seed: int = 0) -> np.ndarray:
        return self.act_batch(np.asarray(image)[None], np.asarray(state)[None], [instruction],
                              flow_steps=flow_steps, seed=[seed])[0]


def policy_host(policy: str, host: str, device: str, videopred: bool = False) -> str:
    """Where the policy of worker processes runs: ``eval.policy_host``, with ``auto`` = ``main``
    on a CUDA device. The scripted experts read the simulator, a LeRobot policy keeps each
    episode's observation history and action queue, and video prediction scores each episode
    with the policy, so these stay in the workers."""
    if policy in ("expert", "lerobot") or videopred:
        return "worker"
    if host == "auto":
        return "main" if device.startswith("cuda") else "worker"
    return host


def _queued(jobs: Any) -> Iterator[worker.Job]:
    while (job := jobs.get()) is not None:
        yield job


def _serve(index: int, spec: PolicySpec, settings: Settings, jobs: Any, results: Any,
           answers: Any = None) -> None:
    """A worker process: jobs from ``jobs`` until its end mark, records into ``results``."""
    try:
        remote = RemotePolicy(index, results, answers) if answers is not None else None
        worker._init_worker(spec, settings, remote)
        for rec in worker.lockstep(_queued(jobs), settings.batch_envs):
            results.put(("record", rec))
        results.put(("done", index))
    except BaseException as err:  # the parent raises it (as it is, where it pickles)
        try:
            pickle.dumps(err)
        except Exception:
            err = RuntimeError(f"{type(err).__name__}: {err}")
        results.put(("error", err))
    finally:
        worker.close_worker()


def _answer(policy: Any, asks: dict[int, tuple[Any, ...]], answers: list[Any]) -> None:
    """One batched call for every waiting worker; each gets its own rows back."""
    order = sorted(asks)
    parts = [asks[i] for i in order]
    chunks = policy.act_batch(np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
                              [s for p in parts for s in p[2]], flow_steps=parts[0][3],
                              seed=[s for p in parts for s in p[4]])
    start = 0
    for i, p in zip(order, parts, strict=True):
        answers[i].put(chunks[start:start + len(p[4])])
        start += len(p[4])
    asks.clear()


def run_pool(jobs: list[worker.Job], spec: PolicySpec, settings: Settings, workers: int,
             policy: Any = None) -> Iterator[dict[str, Any]]:
    """Records of ``jobs`` run by ``workers`` processes, in the order they finish."""
    ctx = mp.get_context("spawn")
    queue, results = ctx.Queue(), ctx.Queue()
    served = settings.policy_host == "main"
    answers = [ctx.Queue() for _ in range(workers)] if served else [None] * workers
    if served and policy is None:
        policy = spec.load()
    for job in [*jobs, *[None] * workers]:  # one end mark per worker
        queue.put(job)
    procs = [ctx.Process(target=_serve, args=(i, spec, settings, queue, results, answers[i]), daemon=True)
             for i in range(workers)]
    for p in procs:
        p.start()
    running, asks = set(range(workers)), {}
    try:
        while running:
            try:
                kind, *payload = results.get(timeout=GATHER_S if asks else 1.0)
            except Empty:
                if asks:
                    _answer(policy, asks, answers)
                    continue
                dead = [i for i in running if procs[i].exitcode is not None]
                if dead:
                    raise RuntimeError(f"rollout worker {dead[0]} exited (status "
                                       f"{procs[dead[0]].exitcode}) before finishing its jobs") from None
                continue
            if kind == "error":
                raise payload[0]
            if kind == "ask":
                asks[payload[0]] = payload[1]
            elif kind == "done":
                running.discard(payload[0])
            else:
                yield payload[0]
            if asks and set(asks) >= running:  # every worker still running is waiting
                _answer(policy, asks, answers)
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
            p.join()
