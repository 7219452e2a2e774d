"""LIBERO demonstrations for ``wam4d collect --collect.benchmark=libero``.

The benchmark side of collect (``collect/job.py`` runs the slots, writes and
merges). Tasks are named ``SUITE/ID``, e.g. ``libero_spatial/0`` (the task
ids of ``wam4d collect --collect.benchmark=libero --list-tasks``); the
scripted expert is :class:`wam4d.collect.libero_expert.PickPlaceExpert`,
which solves one-predicate pick-and-place goals (LIBERO-Spatial and
LIBERO-Object).

Rendering costs ~50x the physics here, so an episode is recorded in two
passes: the expert runs on physics alone, storing the simulator state before
every action; only a successful episode is then rendered, frame by frame from
those states (images, depth, segmentation, camera and body poses: the frame
shows exactly the state its action was chosen in; a render during stepping
draws body poses one physics substep behind that state, under one grey level
apart on average). Failed attempts cost physics only and are counted in the
provenance.

Each demonstration starts in the placement LIBERO's own samplers draw from its
seed (``DEMO_SCENES``), not in one of the 50 fixed scenes per task that
evaluation uses, as LIBERO's own demonstrations were recorded apart from its
evaluation scenes; the provenance records this as ``demo_scenes``.

The dataset keeps ``observation.state`` = end-effector position, axis-angle
orientation (robosuite's ``quat2axisangle``, recorded as ``state_convention``)
and both gripper fingers (8-d, as LeRobot's LIBERO datasets) and
the 7-d delta end-effector ``action``; there is no environment-state column
(the simulator state's size differs between scenes). The task of every frame
is the env's instruction.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np

from wam4d.collect.recording import (
    ACTION_KEY,
    STATE_KEY,
    Recording,
    camera_table,
    capture_frame,
    image_features,
)
from wam4d.config import CollectConfig
from wam4d.errors import Wam4dError
from wam4d.progress import get_logger

log = get_logger("wam4d.collect")

NAME = "libero"
ROBOT_TYPE = "panda"
STATE_DOC = "end-effector xyz, axis-angle orientation, two gripper finger positions (proprioception only)"
ORIENTATION = ("upright pinhole image as rendered (LeRobot's LIBERO datasets hold the 180-degree "
               "rotated robosuite frame, i.e. this image mirrored left-right)")
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "grip"]
# Demonstrations start in placements the task's samplers draw from the seed, never in one of
# the 50 fixed scenes evaluation runs on (envs/libero.py: scene_ids).
DEMO_SCENES = "sampled"
# Tasks whose goal the expert can express but never reached (collect/README.md says why).
UNSOLVED = {"libero_spatial/4": "the bowl in the drawer is beyond the arm's reach with the hand pointing down",
            "libero_spatial/6": "the hand strikes the cabinet's top above the bowl"}
# The standard LIBERO suites (hf-libero also lists libero_100, whose task table it lacks).
SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
_NAME = re.compile(r"^(?P<suite>[a-z0-9_]+)/(?P<id>\d+)$")


def parse_task(name: str) -> tuple[str, int]:
    """``SUITE/ID`` -> (suite, task id); fails naming the scheme, the suites and the ids."""
    from wam4d.envs.libero import check_task

    m = _NAME.match(name)
    if m is None:
        raise Wam4dError(f"collect.tasks: LIBERO task {name!r} is not SUITE/ID (e.g. libero_spatial/0); "
                         f"suites: {', '.join(SUITES)}; `wam4d collect --collect.benchmark=libero "
                         "--list-tasks` lists every task")
    suite, task_id = m.group("suite"), int(m.group("id"))
    if suite not in SUITES:
        raise Wam4dError(f"collect.tasks: unknown LIBERO suite {suite!r} in {name!r}; suites: "
                         f"{', '.join(SUITES)}")
    check_task(suite, task_id)
    return suite, task_id


def check_tasks(tasks: tuple[str, ...] | list[str]) -> None:
    """Every task parses and has a goal the scripted expert can solve (no scene is built)."""
    from wam4d.collect.libero_expert import goal_objects
    from wam4d.envs.libero import bddl_problem

    for name in tasks:
        goal_objects(bddl_problem(*parse_task(name)))


def check_cameras(cameras: tuple[str, ...] | list[str]) -> None:
    from wam4d.envs.libero import CAMERAS

    bad = [c for c in cameras if c not in CAMERAS]
    if bad:
        raise Wam4dError(f"collect.cameras: {', '.join(bad)} is not a LIBERO camera; LIBERO has "
                         f"{', '.join(CAMERAS)} (e.g. --collect.cameras=[{','.join(CAMERAS)}])")


def check(cfg: CollectConfig) -> None:
    """Refuse a LIBERO collection that cannot run, before any worker starts."""
    check_cameras(cfg.cameras)
    check_tasks(cfg.tasks)
    for task in cfg.tasks:
        if task in UNSOLVED:
            log.warning("collect.tasks: the scripted expert has never solved %s (%s); expect it among "
                        "the unsolved tasks", task, UNSOLVED[task])


def task_list() -> list[tuple[str, str]]:
    """``(SUITE/ID, instruction)`` of every task of the standard suites; tasks whose goal the
    scripted expert cannot solve say so."""
    from wam4d.collect.libero_expert import goal_objects
    from wam4d.envs.libero import bddl_problem, suite_tasks

    rows = []
    for suite in SUITES:
        for i, (_, text) in enumerate(suite_tasks(suite)):
            try:
                goal_objects(bddl_problem(suite, i))
            except Wam4dError:
                text += "  (no scripted expert for this goal)"
            if f"{suite}/{i}" in UNSOLVED:
                text += f"  (the scripted expert fails here: {UNSOLVED[f'{suite}/{i}']})"
            rows.append((f"{suite}/{i}", text))
    return rows


def instruction(task: str) -> str:
    from wam4d.envs.libero import suite_tasks

    suite, task_id = parse_task(task)
    return suite_tasks(suite)[task_id][1]


def open_task(task: str, cfg: CollectConfig) -> Any:
    from wam4d.envs.libero import LiberoTask

    suite, task_id = parse_task(task)
    return LiberoTask(suite, task_id, image_size=cfg.image_size, cameras=tuple(cfg.cameras))


def features(cfg: CollectConfig) -> dict[str, Any]:
    from wam4d.envs.libero import PROPRIO_NAMES

    feats = image_features(cfg)
    feats[STATE_KEY] = {"dtype": "float32", "shape": (len(PROPRIO_NAMES),), "names": PROPRIO_NAMES}
    feats[ACTION_KEY] = {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": ACTION_NAMES}
    return feats


def record(task: Any, seed: int, cfg: CollectConfig) -> Recording:
    """Run the expert on physics from ``seed``; render the stored states if it succeeded."""
    from wam4d.collect.libero_expert import PickPlaceExpert

    rec = Recording(tuple(cfg.cameras))
    proprio = task.reset(seed, scene=DEMO_SCENES)
    expert = PickPlaceExpert(task)
    states = []
    for _ in range(min(cfg.horizon, task.max_steps)):
        states.append(task.get_state())
        action = np.clip(expert.act(proprio), -1.0, 1.0).astype(np.float32)
        rec.add({STATE_KEY: proprio, ACTION_KEY: action})
        proprio, _, info = task.step(action)
        if info["success"]:
            rec.success = True
            break
    rec.info["steps"] = len(states)
    if rec.success:
        for state in states:
            task.set_state(state)
            capture_frame(rec, task, cfg)
        task.set_state(states[0])
        rec.info.update(cameras=camera_table(task, tuple(cfg.cameras)), fps=task.fps)
    return rec


def cameras_and_fps(cfg: CollectConfig, kept: list[dict[str, Any]]) -> tuple[dict[str, Any], int]:
    """The provenance camera table (first frame of the first kept episode) and fps.

    Read from that episode's done marker, so no LIBERO scene is built again for it.
    """
    first = kept[0]
    if "cameras" not in first or "fps" not in first:
        raise Wam4dError(f"slot {first['slot']}: its done marker records no cameras; delete that part's "
                         "folder and run `wam4d collect --resume` to record it again")
    return first["cameras"], int(first["fps"])
