"""Meta-World demonstrations for ``wam4d collect``: tasks, features and the recording loop.

The benchmark side of collect (``collect/job.py`` runs the slots, writes and
merges): Meta-World's bundled scripted policies act on the full 39-d
observation; the dataset keeps proprioception as ``observation.state`` and
the privileged observation apart as ``privileged.environment_state`` (outside LeRobot's
observation namespace, so no stock LeRobot policy takes it as an input).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from wam4d.collect.recording import (
    ACTION_KEY,
    ENV_STATE_KEY,
    STATE_KEY,
    Recording,
    camera_table,
    capture_frame,
    image_features,
)
from wam4d.config import CollectConfig

NAME = "metaworld"
ROBOT_TYPE = "sawyer"
# Every seed is its own scene (object and goal positions drawn from it), in demos and evaluation.
DEMO_SCENES = "seeded"
STATE_DOC = "hand xyz, gripper, previous hand xyz, previous gripper (proprioception only)"
ORIENTATION = "upright (rendered image rotated 180 degrees)"


def check_tasks(tasks: tuple[str, ...] | list[str]) -> None:
    from wam4d.envs.metaworld import check_tasks as check

    check(tasks)


def check(cfg: CollectConfig) -> None:
    """Refuse unknown tasks before any worker starts (cameras are checked per scene)."""
    check_tasks(cfg.tasks)


def task_list() -> list[tuple[str, str]]:
    """``(task, instruction)`` of every task (``wam4d collect --list-tasks``)."""
    from wam4d.envs.metaworld import instruction, task_names

    return [(name, instruction(name)) for name in task_names()]


def instruction(task: str) -> str:
    from wam4d.envs.metaworld import instruction as text

    return text(task)


def open_task(task: str, cfg: CollectConfig) -> Any:
    from wam4d.envs.metaworld import MetaWorldTask

    return MetaWorldTask(task, cfg.image_size, cfg.cameras)


def features(cfg: CollectConfig) -> dict[str, Any]:
    from wam4d.envs.metaworld import PROPRIO_NAMES

    feats = image_features(cfg)
    feats[STATE_KEY] = {"dtype": "float32", "shape": (len(PROPRIO_NAMES),), "names": PROPRIO_NAMES}
    feats[ENV_STATE_KEY] = {"dtype": "float32", "shape": (39,), "names": None}
    feats[ACTION_KEY] = {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "grip"]}
    return feats


def record(task: Any, seed: int, cfg: CollectConfig) -> Recording:
    """Run the scripted expert from ``seed``; record frames until success or the horizon."""
    from wam4d.envs.metaworld import proprio

    rec = Recording(tuple(cfg.cameras))
    obs = task.reset(seed)
    policy = task.expert()
    for _ in range(min(cfg.horizon, task.max_steps)):
        capture_frame(rec, task, cfg)
        action = np.clip(policy.get_action(obs), -1.0, 1.0).astype(np.float32)
        rec.add({STATE_KEY: proprio(obs), ENV_STATE_KEY: obs.astype(np.float32), ACTION_KEY: action})
        obs, _, info = task.step(action)
        if info.get("success", 0.0) >= 1.0:
            rec.success = True
            break
    return rec


def cameras_and_fps(cfg: CollectConfig, kept: list[dict[str, Any]]) -> tuple[dict[str, Any], int]:
    """The provenance camera table and fps, from a fresh env of the first task (cameras are fixed)."""
    probe = open_task(cfg.tasks[0], cfg)
    probe.reset(cfg.seed)
    cams, fps = camera_table(probe, tuple(cfg.cameras)), probe.fps
    probe.close()
    return cams, fps
