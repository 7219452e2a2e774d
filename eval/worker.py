"""The worker side of rollouts: jobs, the environments and policy of one worker, lockstep.

A worker (a spawned process, or the caller itself with ``eval.workers: 1``) holds
its policy and one environment per task and slot (:func:`_init_worker`), and
runs jobs on ``eval.batch_envs`` slots in lockstep (:func:`lockstep`): every slot
steps to its next decision, then one policy call answers all of them. The
process pool around workers is :mod:`wam4d.eval.pool`; what the parent does with
the records is :mod:`wam4d.eval.rollout`.
"""

from __future__ import annotations

import copy
import os
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from wam4d.eval.episode import EpisodeRun, Settings, decide
from wam4d.eval.perturb import PerturbedTask, build_all
from wam4d.eval.policies import PolicySpec

# Playback rate of rollout videos. Meta-World steps at 80 Hz, so real time would play a
# 200-step episode in 2.5 s and a 20-step one in 0.26 s; 20 fps (a quarter of real time) plays
# them in 10 s and 1 s, slow enough to follow the gripper, and keeps durations comparable.
VIDEO_FPS = 20


@dataclass(frozen=True)
class Condition:
    """A named set of perturbations at one level and seed ('clean' has none)."""

    name: str
    perturbations: tuple[str, ...] = ()
    level: int = 1
    seed: int = 0

    def build(self, benchmark: str = "metaworld") -> list[Any]:
        return build_all(self.perturbations, self.level, self.seed, benchmark)


@dataclass(frozen=True)
class Job:
    condition: Condition
    task: str
    episode: int
    seed: int
    video: str = ""  # mp4 path to write, '' = none
    out_dir: str = ""
    replay: bool = False  # a finished episode run again for its video (record -> videos.jsonl)


# -- worker processes -------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _init_worker(spec: PolicySpec, settings: Settings, policy: Any = None, process: bool = True) -> None:
    """Set up this process (a spawned worker, or the caller itself when ``process`` is False)."""
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    if process:  # one core per worker: single-threaded rendering and inference
        os.environ.setdefault("LP_NUM_THREADS", "1")
        import torch

        torch.set_num_threads(1)
    _WORKER.clear()
    _WORKER.update(policy=policy if policy is not None else spec.load(), settings=settings, envs={},
                   copies={})


def _task_env(task: str, scene: str = "", slot: int = 0) -> Any:
    """Slot ``slot``'s task in ``scene`` ('' = its own; LIBERO-Plus scene variants otherwise),
    kept for the slot's next episodes. A LIBERO scene takes 10-40 s to build and holds about
    1.5 GB, so one scene per task and slot is kept: asking for another closes it (jobs come
    condition by condition, so each scene is built once per condition and slot)."""
    from wam4d.envs.simulators import make_task

    envs = _WORKER["envs"]
    if (slot, task, scene) not in envs:
        for key in [k for k in envs if k[:2] == (slot, task)]:
            envs.pop(key).close()
        s: Settings = _WORKER["settings"]
        envs[slot, task, scene] = make_task(s.benchmark, task, s.image_size, (s.camera,), scene,
                                            budget=s.libero_budget)
    return envs[slot, task, scene]


def condition_env(task: str, perturbations: list[Any], benchmark: str, slot: int = 0) -> PerturbedTask:
    """The perturbed task of one job (a LIBERO-Plus scene variant where one is asked for)."""
    from wam4d.eval.perturb_libero import perturbed, scene

    name = scene(perturbations, task) if benchmark == "libero" else ""
    return perturbed(_task_env(task, name, slot), perturbations, benchmark)


def _slot_policy(slot: int) -> Any:
    """The policy of slot ``slot``: the worker's, or for a policy that keeps per-episode state
    (it has ``reset``, as the scripted experts), a copy per further slot."""
    policy = _WORKER["policy"]
    if slot == 0 or not hasattr(policy, "reset"):
        return policy
    if slot not in _WORKER["copies"]:
        _WORKER["copies"][slot] = copy.deepcopy(policy)
    return _WORKER["copies"][slot]


def start_job(job: Job, slot: int = 0) -> EpisodeRun:
    """The episode of ``job``, reset and ready to run in slot ``slot`` of this worker."""
    settings: Settings = _WORKER["settings"]
    env = condition_env(job.task, job.condition.build(settings.benchmark), settings.benchmark, slot)
    keep = bool(job.video) or settings.videopred
    return EpisodeRun(env, _slot_policy(slot), job.task, job.seed, settings, keep_frames=keep)


def _finish_job(job: Job, run: EpisodeRun) -> dict[str, Any]:
    """The record of a finished job; its video written."""
    settings: Settings = _WORKER["settings"]
    ep = run.finish()
    rec = {"condition": job.condition.name, "episode": job.episode, **ep.record}
    if job.video:
        from wam4d.figures import write_mp4

        write_mp4(job.video, ep.frames, fps=VIDEO_FPS)
        rec["video"] = job.video
    if job.replay:
        rec["replay"] = True
    if settings.videopred:
        from wam4d.eval.video_scores import score_predictions

        rec["videopred"] = score_predictions(
            ep.frames, ep.predictions, _WORKER["policy"], out_dir=job.out_dir if job.episode == 0 else "",
            name=f"{job.task}_ep{job.episode:03d}")
    return rec


def lockstep(jobs: Iterator[Job], k: int) -> Iterator[dict[str, Any]]:
    """Run ``jobs`` on ``k`` slots of this worker, yielding each record as its episode ends.

    Every slot steps to its next decision, then one policy call answers all of them
    (:func:`~wam4d.eval.episode.decide`); a finished episode's slot takes the next job. An
    episode is a function of its job alone (seeds, perturbations, sensor noise and policy
    noise are its own), so only the policy's batched arithmetic depends on ``k``."""
    slots: list[tuple[Job, EpisodeRun] | None] = [None] * k
    more = True
    while True:
        for i in range(k):
            if slots[i] is None and more:
                job = next(jobs, None)
                more = job is not None
                if job is not None:
                    slots[i] = (job, start_job(job, i))
        live = [(i, s) for i, s in enumerate(slots) if s is not None]
        if not live:
            return
        waiting = []
        for i, (job, run) in live:
            if run.advance():
                waiting.append(run)
            else:
                slots[i] = None
                yield _finish_job(job, run)
        if waiting:
            decide(waiting, _WORKER["policy"])


def close_worker() -> None:
    for env in _WORKER.get("envs", {}).values():
        env.close()
    _WORKER.clear()
