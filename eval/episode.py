"""One closed-loop episode, as a state machine that a worker can step beside others.

:class:`EpisodeRun` holds everything of one episode (its environment, policy
noise keyed by (seed, step), queued actions, kept frames, progress); it stops
where the policy must be asked (:meth:`EpisodeRun.advance`) and goes on with
the chunk it is given (:meth:`EpisodeRun.decide`). :func:`decide` answers
every episode waiting at once: one batched call where the policy has
``act_batch``, with each observation's own seed, so an episode's noise does not
depend on which episodes share its batch. :func:`run_episode` is one episode
alone, the rollout loop described in :mod:`wam4d.eval.rollout`.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wam4d.errors import Wam4dError
from wam4d.eval.metrics import ProgressTracker
from wam4d.eval.perturb import PerturbedTask


@dataclass(frozen=True)
class Settings:
    """How episodes are run (the same for every condition of a run)."""

    camera: str
    image_size: int
    horizon: int
    execute_steps: int
    flow_steps: int
    videopred: bool = False
    videopred_flow_steps: int = 1  # denoising steps of the predicted frames (1 = the mean prediction)
    videopred_samples: int = 1  # noise draws averaged per predicted frame
    benchmark: str = "metaworld"  # wam4d.envs.simulators: which simulator and task names
    action_dim: int = 4  # the benchmark's action size (a policy's chunk must match it)
    batch_envs: int = 1  # environments a worker steps together (one policy call for all of them)
    policy_host: str = "worker"  # where worker processes' policy runs: 'worker' or 'main' (eval/pool.py)
    libero_budget: str = "lerobot"  # LIBERO's episode budget per suite (envs/libero.py: max_steps)


@dataclass
class Episode:
    """What one episode produced (``frames`` only when asked for)."""

    record: dict[str, Any]
    frames: list[np.ndarray] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    predictions: list[tuple[int, np.ndarray]] = field(default_factory=list)


def act_seed(seed: int, step: int) -> int:
    return zlib.crc32(f"{seed}:{step}".encode()) & 0x7FFFFFFF


class EpisodeRun:
    """One episode from its reset to its end; ``policy`` is this episode's (see the module doc)."""

    def __init__(self, env: PerturbedTask, policy: Any, task: str, seed: int, settings: Settings, *,
                 keep_frames: bool = False) -> None:
        from wam4d.envs import simulators

        self.env, self.policy, self.task, self.seed, self.settings = env, policy, task, seed, settings
        self.keep = keep_frames
        self.privileged = bool(getattr(policy, "needs_privileged", False))
        if hasattr(policy, "reset"):
            policy.reset(task=task, seed=seed)
        self.obs = env.reset(seed)
        self.instruction = env.instruction
        self.tracker = ProgressTracker()
        self.episode = Episode({})
        self.queue: list[np.ndarray] = []
        self.image: np.ndarray | None = None
        self.start, self.act_time = time.perf_counter(), 0.0
        self.decisions, self.steps, self.ret = 0, 0, 0.0
        self.truncated = self.ended = False
        self.limit = min(settings.horizon, int(getattr(env, "max_steps", settings.horizon)))
        self._proprio = lambda obs: simulators.proprio(settings.benchmark, obs)

    def advance(self) -> bool:
        """Step through the queued actions; True when the policy must be asked (the camera
        rendered for it), False when the episode is over."""
        while self.steps < self.limit and not self.ended:
            # Render only where the image is used: at a decision, or for a kept frame.
            # Rendering is the dearest part of a step and leaves the simulation untouched.
            image = self.env.render(self.settings.camera) if self.keep or not self.queue else None
            if self.keep:
                self.episode.frames.append(image)
                self.episode.states.append(self._proprio(self.obs))
            if not self.queue:
                self.image = image
                return True
            self._step()
        return False

    def request(self) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """What the policy is asked with now: image, state and the keyword arguments of ``act``."""
        from wam4d.envs import simulators

        kwargs: dict[str, Any] = {"flow_steps": self.settings.flow_steps, "seed": act_seed(self.seed, self.steps)}
        if self.privileged:
            kwargs["privileged"] = simulators.privileged(self.settings.benchmark, self.env, self.obs)
        assert self.image is not None, "request() before advance() stopped at a decision"
        return self.image, self._proprio(self.obs), kwargs

    def decide(self, chunk: Any, seconds: float, seed: int) -> None:
        """Queue the first ``execute_steps`` actions of ``chunk`` and take the first of them;
        ``seconds``: this episode's share of the policy's time."""
        s = self.settings
        if s.videopred:
            t0 = time.perf_counter()
            self.episode.predictions.append((self.steps, np.asarray(self.policy.predict_video(
                self.image, self._proprio(self.obs), self.instruction, flow_steps=s.videopred_flow_steps,
                samples=s.videopred_samples, seed=seed))))
            seconds += time.perf_counter() - t0
        self.act_time += seconds
        self.decisions += 1
        chunk = np.asarray(chunk, dtype=np.float64)
        if (chunk.ndim != 2 or chunk.shape[1] != s.action_dim or not len(chunk)
                or not np.isfinite(chunk).all()):
            raise Wam4dError(f"policy returned an action chunk of shape {chunk.shape} (need "
                             f"[chunk, {s.action_dim}], finite) for {self.task} seed {self.seed}")
        self.queue = list(chunk[: s.execute_steps])
        self._step()

    def _step(self) -> None:
        self.obs, reward, info = self.env.step(np.clip(self.queue.pop(0), -1.0, 1.0))
        self.ret += reward
        self.steps += 1
        self.tracker.update(info)
        if self.tracker.success:
            self.ended = True
        elif info.get("truncated"):
            self.truncated = self.ended = True

    def finish(self) -> Episode:
        """The episode's record (and its frames, when kept)."""
        if self.keep:
            self.episode.frames.append(self.env.render(self.settings.camera))
        t = self.tracker
        self.episode.record = {
            "task": self.task, "seed": int(self.seed), "success": t.success, "progress": t.score,
            "subgoals": dict(t.reached), "length": self.steps, "return": round(self.ret, 4),
            "truncated": self.truncated, "instruction": self.instruction, "decisions": self.decisions,
            "seconds": round(time.perf_counter() - self.start, 4), "policy_seconds": round(self.act_time, 4),
            "perturbations": self.env.describe(),
        }
        return self.episode


def decide(runs: list[EpisodeRun], policy: Any) -> None:
    """Answer every run waiting on a decision: one ``policy.act_batch`` call with each
    observation's own seed where the policy has one and several wait, else each run's own
    policy once (a policy with per-episode state, as the scripted experts, is one per run)."""
    asked = [run.request() for run in runs]
    if len(runs) > 1 and hasattr(policy, "act_batch") and not runs[0].privileged:
        t0 = time.perf_counter()
        chunks = policy.act_batch(np.stack([a[0] for a in asked]), np.stack([a[1] for a in asked]),
                                  [run.instruction for run in runs], flow_steps=asked[0][2]["flow_steps"],
                                  seed=[a[2]["seed"] for a in asked])
        share = (time.perf_counter() - t0) / len(runs)
        for run, chunk, (_, _, kwargs) in zip(runs, chunks, asked, strict=True):
            run.decide(chunk, share, kwargs["seed"])
        return
    for run, (image, state, kwargs) in zip(runs, asked, strict=True):
        t0 = time.perf_counter()
        chunk = run.policy.act(image, state, run.instruction, **kwargs)
        run.decide(chunk, time.perf_counter() - t0, kwargs["seed"])


def run_episode(env: PerturbedTask, policy: Any, task: str, seed: int, settings: Settings, *,
                keep_frames: bool = False) -> Episode:
    """One closed-loop episode; returns its record (success, progress, length, ...)."""
    run = EpisodeRun(env, policy, task, seed, settings, keep_frames=keep_frames)
    while run.advance():
        decide([run], policy)
    return run.finish()
