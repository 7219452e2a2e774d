"""Each ``benchmark``'s simulator (metaworld, libero) behind one small interface.

``metaworld`` (:mod:`wam4d.envs.metaworld`, tasks like ``reach-v3``, 4-d
actions) and ``libero`` (:mod:`wam4d.envs.libero`, tasks named
``<suite>/<task id>`` like ``libero_spatial/0``, 7-d actions). Both give a task
with ``reset(seed)``, ``step(action)``, ``render(camera)``, ``instruction``
and ``max_steps``; they differ in what ``reset`` / ``step`` return
(:func:`proprio` turns it into the policy's 8-d state) and in task names.

Which benchmark a checkpoint belongs to is recorded by ``wam4d collect`` in the
dataset provenance (``benchmark``; older Meta-World datasets say
``source: metaworld``); without provenance the action size decides.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from wam4d.errors import Wam4dError

BENCHMARKS = ("metaworld", "libero")
ACTION_DIMS = {"metaworld": 4, "libero": 7}
LABELS = {"metaworld": "Meta-World", "libero": "LIBERO"}

# How each benchmark's 8-d state is computed, recorded by ``wam4d collect`` in the dataset's
# provenance (``state_convention``). LIBERO's orientation is robosuite's / LeRobot's axis-angle
# (envs/libero.py: axis_angle). Datasets recorded before the field existed flipped LIBERO's
# quaternion to w >= 0 first, so their state jumps where a gripper pointing down sits.
STATE_CONVENTIONS = {"metaworld": "hand-gripper", "libero": "robosuite-axis-angle"}
STATE_CONVENTIONS_BEFORE_RECORDED = {"metaworld": "hand-gripper", "libero": "w-positive-axis-angle"}
# Columns of a benchmark's collected state that wam4d's expert never commands: the LIBERO expert
# holds the hand's orientation, so the axis-angle columns move only by the controller's wobble,
# which follows the expert's own past moves (results/libero_spatial_cpu_v2/README.md).
EXPERT_HELD_STATE = {"libero": (3, 4, 5)}


def check(benchmark: str) -> str:
    if benchmark not in BENCHMARKS:
        raise Wam4dError(f"unknown benchmark {benchmark!r}; available: {', '.join(BENCHMARKS)}")
    return benchmark


def libero_task(name: str) -> tuple[str, int]:
    """``'libero_spatial/3'`` -> ``('libero_spatial', 3)``; the suite and id are checked."""
    from wam4d.envs import libero

    suite, sep, tid = str(name).partition("/")
    if not sep or not tid.isdigit():
        raise Wam4dError(f"{name!r} is not a LIBERO task name: LIBERO tasks are named "
                         "<suite>/<task id>, e.g. libero_spatial/0")
    libero.check_task(suite, int(tid))  # an unknown suite fails listing the suites
    return suite, int(tid)


def looks_like(benchmark: str, task: str) -> bool:
    """Whether ``task`` is spelled like a task name of ``benchmark`` (no package import)."""
    suite, sep, tid = str(task).partition("/")
    is_libero = bool(sep) and tid.isdigit() and suite.startswith("libero")
    return is_libero if benchmark == "libero" else not is_libero


def check_tasks(benchmark: str, tasks: tuple[str, ...] | list[str], where: str = "eval") -> None:
    """Every name a task of ``benchmark``; a name of the other benchmark says so."""
    wrong = [t for t in tasks if not looks_like(benchmark, t)]
    if wrong:
        other = next(b for b in BENCHMARKS if b != benchmark)
        raise Wam4dError(f"{where}: the policy was trained on {LABELS[benchmark]} "
                         f"({ACTION_DIMS[benchmark]}-d actions) but task(s) {', '.join(wrong)} are "
                         f"{LABELS[other]} tasks; a {LABELS[benchmark]} checkpoint is evaluated on "
                         f"{LABELS[benchmark]} tasks only")
    if benchmark == "metaworld":
        from wam4d.envs.metaworld import check_tasks as check_metaworld

        check_metaworld(tuple(tasks))
    else:
        for t in tasks:
            libero_task(t)


def make_task(benchmark: str, task: str, image_size: int, cameras: tuple[str, ...],
              scene: str = "", budget: str = "lerobot") -> Any:
    """The task ``task`` rendered at ``image_size``; ``scene`` names a LIBERO-Plus scene variant,
    ``budget`` LIBERO's episode budget (envs/libero.py: max_steps)."""
    if benchmark == "metaworld":
        if scene:
            raise Wam4dError(f"Meta-World task {task} has no scene variant {scene!r}")
        from wam4d.envs.metaworld import MetaWorldTask

        return MetaWorldTask(task, image_size, cameras)
    suite, tid = libero_task(task)
    if scene:
        from wam4d.envs.libero_plus import LiberoPlusTask

        return LiberoPlusTask(suite, tid, scene, image_size, cameras, budget=budget)
    from wam4d.envs.libero import LiberoTask

    return LiberoTask(suite, tid, image_size, cameras, budget=budget)


def proprio(benchmark: str, obs: np.ndarray) -> np.ndarray:
    """The policy's 8-d state from what the task's ``reset`` / ``step`` returned."""
    if benchmark == "metaworld":
        from wam4d.envs.metaworld import proprio as metaworld_proprio

        return metaworld_proprio(obs)
    return np.asarray(obs, dtype=np.float32)  # LiberoTask returns the proprio state itself


def privileged(benchmark: str, env: Any, obs: Any) -> Any:
    """What a scripted expert reads: Meta-World's full observation, LIBERO's task itself
    (the expert plans from the simulator's object poses); ``env`` is the perturbed task."""
    return obs if benchmark == "metaworld" else env.task


def of_dataset(provenance: dict[str, Any] | None, action_dim: int, where: str) -> str:
    """The benchmark a dataset was collected in: its provenance, else its action size."""
    prov = provenance or {}
    name = prov.get("benchmark") or prov.get("source")
    if name in BENCHMARKS:
        if action_dim and action_dim != ACTION_DIMS[name]:
            raise Wam4dError(f"{where}: the dataset was collected in {LABELS[name]} "
                             f"({ACTION_DIMS[name]}-d actions) but the policy outputs {action_dim}-d actions")
        return str(name)
    by_dim = [b for b, d in ACTION_DIMS.items() if d == action_dim]
    if not by_dim:
        raise Wam4dError(f"{where}: {action_dim}-d actions match no benchmark "
                         f"({', '.join(f'{LABELS[b]}: {d}' for b, d in ACTION_DIMS.items())}); "
                         "set eval.dataset to the training dataset (its provenance names the benchmark)")
    return by_dim[0]


def state_convention(provenance: dict[str, Any], benchmark: str) -> str:
    """How the state of a dataset of ``benchmark`` was computed: recorded, else what collect did
    before it recorded it."""
    return str(provenance.get("state_convention") or STATE_CONVENTIONS_BEFORE_RECORDED[benchmark])


def check_state_convention(provenance: dict[str, Any] | None, dataset: str, where: str) -> None:
    """Refuse a dataset whose state is computed otherwise than its simulator computes it now (a
    policy trained on it would be fed states it never saw); one without provenance, or of no
    benchmark known here, passes."""
    prov = provenance or {}
    benchmark = prov.get("benchmark") or prov.get("source")
    if benchmark not in BENCHMARKS:
        return
    theirs, mine = state_convention(prov, benchmark), STATE_CONVENTIONS[benchmark]
    if theirs != mine:
        raise Wam4dError(
            f"{where}: dataset {dataset} holds {LABELS[benchmark]} states of convention {theirs!r}, the "
            f"simulator now gives {mine!r} (the end-effector orientation as robosuite's and LeRobot's "
            "axis-angle, without the old flip to w >= 0); a policy trained on it would see states it "
            "never learnt: collect the dataset again (wam4d collect --overwrite) and train on that")


def held_state_advice(provenance: dict[str, Any] | None, state_key: str, state_index: tuple[int, ...],
                      state_size: int, dataset: str) -> str:
    """Why a policy should not see the state columns that a wam4d collection's expert never
    commands, and the setting that drops them ('' when it sees none, or the data is not such a
    collection)."""
    prov = provenance or {}
    held = EXPERT_HELD_STATE.get(prov.get("benchmark") or prov.get("source"), ())
    seen = [c for c in held if c < state_size and (not state_index or c in state_index)]
    if state_key != "observation.state" or not seen:
        return ""
    keep = [c for c in (state_index or range(state_size)) if c not in held]
    return (f"train.state_dims: dataset {dataset} was collected by wam4d's "
            f"{LABELS[prov.get('benchmark') or prov.get('source')]} expert, which never turns the "
            f"hand, and the policy sees its state columns {seen} (the orientation): they move only by "
            "the controller's wobble, which tells the policy where in a demonstration it is, so it "
            f"loses its place in closed loop; train with --train.state_dims='{keep}'")
