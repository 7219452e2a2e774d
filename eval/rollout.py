"""Closed-loop episodes in Meta-World or LIBERO, run by one worker process per core.

Each worker steps ``eval.batch_envs`` environments in lockstep (:func:`~wam4d.eval.worker.lockstep`) and asks
the policy once for all of them; episodes are the same whatever that number
(:mod:`wam4d.eval.episode`).

Observation at step t: the task's own upright render of the policy's camera at
the dataset's resolution (the same :class:`~wam4d.envs.metaworld.MetaWorldTask` or
:class:`~wam4d.envs.libero.LiberoTask` code that wrote the demonstrations; the
policy resizes with the trainer's code) and the 8-d state
(:func:`wam4d.envs.simulators.proprio`); the policy returns an action chunk, of which the first
``execute_steps`` actions are executed (clipped to [-1, 1], as in collection)
before it is asked again. The camera is rendered only at these decisions (and
for every step of an episode whose frames are kept), because rendering costs
more than the simulation step and the policy sees nothing in between. An
episode ends at success, at the task's own truncation or after ``horizon`` steps.

Results are one JSON line per episode in ``<condition dir>/episodes.jsonl``,
written by the parent as they arrive; a resumed run skips the episodes already
there, so nothing finished is redone and nothing unfinished is marked done.

Videos (``<condition dir>/videos/<task>_ep<k>.mp4``, played at
:data:`VIDEO_FPS`): per task, the first successful and the first failed
episode, then the second of each, ... (:func:`pick_videos`). Outcomes are
known only afterwards, so episode 0 (always picked first) keeps its frames in
the rollout pass and the other picked episodes are replayed once every
episode has run (:func:`plan_video_jobs`; an episode is a function of its
seed, so the replay is the same episode). A replay's record goes to
``videos.jsonl``, and the summary says whether it matched the recorded one.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from wam4d.errors import Wam4dError
from wam4d.eval.episode import Episode, EpisodeRun, Settings, act_seed, decide, run_episode  # noqa: F401 (re-exported)
from wam4d.eval.policies import PolicySpec
from wam4d.eval.pool import run_pool
from wam4d.eval.shards import read_jsonl
from wam4d.eval.worker import (  # noqa: F401 (re-exported)
    VIDEO_FPS,
    Condition,
    Job,
    _init_worker,
    close_worker,
    lockstep,
)
from wam4d.progress import bar
from wam4d.threads import usable_cores


def _iter_results(jobs: list[Job], spec: PolicySpec, settings: Settings, workers: int,
                  policy: Any = None) -> Iterator[dict[str, Any]]:
    if workers <= 1:
        _init_worker(spec, settings, policy, process=False)
        try:
            yield from lockstep(iter(jobs), settings.batch_envs)
        finally:
            close_worker()
        return
    yield from run_pool(jobs, spec, settings, workers, policy)


def episodes_path(cond_dir: str | Path) -> Path:
    return Path(cond_dir) / "episodes.jsonl"


def videos_path(cond_dir: str | Path) -> Path:
    """Records of the episodes replayed for their videos."""
    return Path(cond_dir) / "videos.jsonl"


def video_path(cond_dir: str | Path, task: str, episode: int) -> Path:
    return Path(cond_dir) / "videos" / f"{task}_ep{episode:03d}.mp4"


def read_episodes(cond_dir: str | Path) -> list[dict[str, Any]]:
    """Finished episode records of a condition (a torn last line is ignored)."""
    return read_jsonl(episodes_path(cond_dir))


def _append(path: Path, rec: dict[str, Any]) -> None:
    with open(path, "a") as fh:
        fh.write(json.dumps(rec) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def pick_videos(records: list[dict[str, Any]], per_task: int) -> dict[str, list[dict[str, Any]]]:
    """The episodes that get a video, per task: ``per_task`` of them, the first success and the
    first failure (by episode index) before the second of each, and so on; where one outcome
    runs out the other fills in. Episode 0 is always picked first."""
    by_task: dict[str, list[dict[str, Any]]] = {}
    for rec in sorted(records, key=lambda r: r["episode"]):
        by_task.setdefault(rec["task"], []).append(rec)
    picked = {}
    for task in sorted(by_task):
        seen = {True: 0, False: 0}
        ranked = []
        for rec in by_task[task]:
            outcome = bool(rec["success"])
            ranked.append((seen[outcome], rec["episode"], rec))
            seen[outcome] += 1
        picked[task] = [rec for *_, rec in sorted(ranked, key=lambda x: x[:2])[:per_task]]
    return picked


def plan_jobs(conditions: list[Condition], tasks: tuple[str, ...], seeds: list[int],
              cond_dirs: dict[str, Path], videos: int,
              recorded: dict[str, set[tuple[str, int]]] | None = None) -> list[Job]:
    """Every (condition, task, episode) not yet recorded (in ``recorded``, by condition, where
    given, else in the condition's folder); episode 0 of every task keeps its frames when
    videos are asked for (it is always picked, see :func:`pick_videos`)."""
    jobs = []
    for cond in conditions:
        d = cond_dirs[cond.name]
        done = ({(r["task"], r["episode"]) for r in read_episodes(d)} if recorded is None
                else recorded.get(cond.name, set()))
        for k, seed in enumerate(seeds):
            for task in tasks:
                if (task, k) in done:
                    continue
                video = str(video_path(d, task, k)) if videos and k == 0 else ""
                jobs.append(Job(cond, task, k, seed, video, str(d)))
    return jobs


def _finished(cond_dir: Path, tasks: tuple[str, ...], n_seeds: int) -> list[dict[str, Any]]:
    return [r for r in read_episodes(cond_dir) if r["task"] in tasks and r["episode"] < n_seeds]


def plan_video_jobs(conditions: list[Condition], tasks: tuple[str, ...], n_seeds: int,
                    cond_dirs: dict[str, Path], videos: int) -> list[Job]:
    """Replays of the finished episodes picked for a video that have none yet."""
    jobs = []
    for cond in conditions:
        d = cond_dirs[cond.name]
        made = {(r["task"], r["episode"]) for r in read_episodes(d) + read_jsonl(videos_path(d))
                if r.get("video")}
        for task, picked in pick_videos(_finished(d, tasks, n_seeds), videos).items():
            jobs += [Job(cond, task, r["episode"], r["seed"], str(video_path(d, task, r["episode"])),
                         str(d), replay=True) for r in picked if (task, r["episode"]) not in made]
    return jobs


def condition_videos(cond_dir: Path, tasks: tuple[str, ...], n_seeds: int,
                     videos: int) -> list[dict[str, Any]]:
    """The picked episodes' videos with what they show (task, seed, outcome); a replayed one
    says whether it matched the recorded episode (``same_as_record``)."""
    replays = {(r["task"], r["episode"]): r for r in read_jsonl(videos_path(cond_dir))}
    out = []
    for task, picked in pick_videos(_finished(cond_dir, tasks, n_seeds), videos).items():
        for rec in picked:
            replay = replays.get((task, rec["episode"]))
            shown = rec if rec.get("video") else replay
            if shown is None:
                continue
            entry = {k: shown[k] for k in ("video", "task", "episode", "seed", "success", "progress", "length")}
            if shown is replay:
                entry["same_as_record"] = all(replay[k] == rec[k] for k in ("success", "length"))
            out.append(entry)
    return out


def run_jobs(jobs: list[Job], spec: PolicySpec, settings: Settings, cond_dirs: dict[str, Path],
             workers: int, desc: str = "rollouts", policy: Any = None) -> None:
    """Run ``jobs`` on ``workers`` processes of ``settings.batch_envs`` slots each (no more
    processes than the jobs fill), appending each record to its condition's file.

    With one worker the jobs run in this process, on ``policy`` when given (else
    ``spec`` is loaded); worker processes load their own copy from ``spec``, or with
    ``settings.policy_host`` 'main' ask this process's ``policy`` (:mod:`wam4d.eval.pool`).
    """
    if not jobs:
        return
    workers = max(1, min(workers or usable_cores(), -(-len(jobs) // settings.batch_envs)))
    for d in cond_dirs.values():
        Path(d).mkdir(parents=True, exist_ok=True)
    progress = bar(total=len(jobs), desc=desc, unit="ep")
    ok = 0
    try:
        for rec in _iter_results(jobs, spec, settings, workers, policy):
            where = videos_path if rec.get("replay") else episodes_path
            _append(where(cond_dirs[rec["condition"]]), rec)
            ok += rec["success"]
            progress.update(1)
            progress.set_postfix(cond=rec["condition"], success=f"{ok}/{progress.n}")
    except Wam4dError:
        raise
    except Exception as err:
        raise Wam4dError(f"rollout failed ({type(err).__name__}: {err}); finished episodes are kept, "
                         "fix the cause and re-run with --resume") from err
    finally:
        progress.close()
