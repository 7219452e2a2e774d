"""Policies as the rollout loop sees them, and how worker processes load them.

A policy is any object with ``act(image, state, instruction, *, flow_steps, seed)
-> np.ndarray [chunk, action size]`` (Meta-World 4, LIBERO 7). Optional: ``reset(task=..., seed=...)`` called before
each episode, ``needs_privileged = True`` to receive Meta-World's full 39-d
observation as ``privileged=`` (only the scripted expert does), and
``predict_video`` for video-prediction analyses.

:class:`PolicySpec` is the picklable recipe a worker process uses to build
its own copy (a checkpoint path, a LeRobot pretrained-policy folder
(:mod:`wam4d.eval.lerobot_policy`) or the scripted expert).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wam4d.errors import Wam4dError
from wam4d.store.dataset_meta import camera_key, camera_name, read_collect_provenance


class ExpertPolicy:
    """Meta-World's scripted expert behind the policy interface.

    It reads the privileged state (object and goal positions), so it is immune to
    visual perturbations; it validates the rollout loop, not a learned model.
    """

    needs_privileged = True
    action_chunk = 1

    def __init__(self) -> None:
        self._experts: dict[str, Any] = {}
        self._current: Any = None

    def reset(self, *, task: str, seed: int) -> None:
        if task not in self._experts:
            from metaworld.policies import ENV_POLICY_MAP

            if task not in ENV_POLICY_MAP:
                raise Wam4dError(f"no scripted expert for task {task!r}")
            self._experts[task] = ENV_POLICY_MAP[task]()
        self._current = self._experts[task]

    def act(self, image: np.ndarray, state: np.ndarray, instruction: str, *,
            privileged: np.ndarray, **_: Any) -> np.ndarray:
        if self._current is None:
            raise RuntimeError("ExpertPolicy.act before reset(task=...)")
        action = np.clip(self._current.get_action(privileged), -1.0, 1.0)
        return action.astype(np.float32)[None]


class LiberoExpertPolicy:
    """LIBERO's scripted pick-and-place expert (the demonstrations' own) behind the policy
    interface. Its privileged input is the task itself: it plans from the simulator's object
    poses at the episode's first step, so visual and language perturbations do not reach it."""

    needs_privileged = True
    action_chunk = 1

    def __init__(self) -> None:
        self._expert: Any = None

    def reset(self, *, task: str, seed: int) -> None:
        from wam4d.collect.libero import check_tasks

        check_tasks([task])  # a goal the expert cannot solve fails before the episode
        self._expert = None

    def act(self, image: np.ndarray, state: np.ndarray, instruction: str, *,
            privileged: Any, **_: Any) -> np.ndarray:
        if self._expert is None:
            from wam4d.collect.libero_expert import PickPlaceExpert

            self._expert = PickPlaceExpert(privileged)
        return np.clip(self._expert.act(state), -1.0, 1.0).astype(np.float32)[None]


EXPERTS = {"metaworld": ExpertPolicy, "libero": LiberoExpertPolicy}


@dataclass(frozen=True)
class PolicySpec:
    """How to build a policy in any process: ``kind`` is 'checkpoint', 'lerobot' or 'expert'."""

    kind: str
    path: str = ""
    device: str = "cpu"
    extra: dict[str, Any] = field(default_factory=dict)

    def load(self) -> Any:
        if self.kind == "expert":
            return EXPERTS[self.extra.get("benchmark", "metaworld")]()
        if self.kind == "checkpoint":
            from wam4d.models.policy import load_policy

            return load_policy(self.path, device=self.device)
        if self.kind == "lerobot":
            from wam4d.eval.lerobot_policy import load_lerobot_policy

            return load_lerobot_policy(self.path, device=self.device)
        raise Wam4dError(f"unknown policy kind {self.kind!r}; use 'checkpoint', 'lerobot' or 'expert'")


@dataclass(frozen=True)
class PolicyInfo:
    """What evaluation needs to know about a policy before any rollout."""

    tasks: tuple[str, ...]          # tasks it was trained on (empty = any)
    camera: str                     # Meta-World camera name
    camera_key: str                 # dataset feature key
    image_size: int                 # dataset (= rendering) resolution
    dataset_root: str               # '' when unknown
    codec: str                      # training video codec ('' when unknown)
    demo_seeds: dict[str, list[int]]
    identity: dict[str, Any]        # what names the model (path, step, checkpoint sha256)
    benchmark: str = "metaworld"    # wam4d.envs.simulators name (from the dataset's provenance)
    demo_scenes: str = "seeded"     # where the demonstrations started (collect's DEMO_SCENES)

    @property
    def action_dim(self) -> int:
        from wam4d.envs.simulators import ACTION_DIMS

        return ACTION_DIMS[self.benchmark]


def _dataset_facts(root: str) -> tuple[dict[str, Any] | None, dict[str, list[int]]]:
    if not root or not Path(root).exists():
        return None, {}
    prov = read_collect_provenance(root)
    if prov is None:
        return None, {}
    seeds: dict[str, list[int]] = {}
    for source in ("demo_seeds", "tried_seeds"):
        for task, values in (prov.get(source) or {}).items():
            seeds.setdefault(task, [])
            seeds[task] = sorted(set(seeds[task]) | {int(v) for v in values})
    return prov, seeds


def expert_info(dataset: str, camera: str, image_size: int, benchmark: str = "") -> PolicyInfo:
    """Facts for the scripted expert of ``benchmark`` (empty: the dataset's, else Meta-World):
    rendering from ``dataset``'s provenance when given."""
    from wam4d.envs.simulators import LABELS, of_dataset

    prov, seeds = _dataset_facts(dataset)
    bench = of_dataset(prov, 0, f"eval.dataset {dataset}") if prov is not None else benchmark or "metaworld"
    if benchmark and benchmark != bench:
        raise Wam4dError(f"eval.policy=expert: eval.benchmark={benchmark} but dataset {dataset} was "
                         f"collected in {LABELS[bench]}; leave eval.benchmark empty or drop eval.dataset")
    default_camera = "corner3" if bench == "metaworld" else "agentview"
    if prov is not None:
        cams = list(prov.get("cameras", {}))
        wanted = camera_name(camera)
        cam = wanted if wanted in cams else (cams[0] if cams else default_camera)
        size = int(prov.get("image_size", image_size))
        tasks: tuple[str, ...] = tuple(prov.get("tasks", ()))
        codec = str(prov.get("codec", ""))
    else:
        cam, size, tasks, codec = camera or default_camera, image_size, (), ""
    cam = camera_name(cam, prov)
    return PolicyInfo(tasks=tasks, camera=cam, camera_key=camera_key(cam), image_size=size,
                      dataset_root=dataset if prov is not None else "", codec=codec, demo_seeds=seeds,
                      identity={"kind": "expert"}, benchmark=bench,
                      demo_scenes=_demo_scenes(prov, bench))


def _demo_scenes(prov: dict[str, Any] | None, benchmark: str) -> str:
    """Where a dataset's demonstrations started; LIBERO datasets recorded before collect said
    so started in the fixed evaluation scenes."""
    if prov is not None and prov.get("demo_scenes"):
        return str(prov["demo_scenes"])
    return "init" if benchmark == "libero" else "seeded"


def checkpoint_info(policy: Any, path: str, dataset_override: str = "") -> PolicyInfo:
    """Facts about a loaded checkpoint policy, its training data read from provenance."""
    dataset = dataset_override or str(getattr(policy, "dataset_root", "") or "")
    prov, seeds = _dataset_facts(dataset)
    key = str(policy.camera)
    hw = tuple(getattr(policy, "dataset_hw", ()) or ())
    if len(hw) == 2 and hw[0] != hw[1]:
        raise Wam4dError(f"{path}: trained on {hw[0]}x{hw[1]} frames; simulator rendering is square")
    size = int(hw[0]) if hw else int(prov["image_size"]) if prov is not None else 0
    if not size:
        raise Wam4dError(f"{path}: cannot tell the training image resolution; set eval.dataset to the "
                         "training dataset root")
    if prov is not None and int(prov.get("image_size", size)) != size:
        raise Wam4dError(f"{path}: trained on {size} px frames but dataset {dataset} holds "
                         f"{prov['image_size']} px; set eval.dataset to the training dataset")
    meta_ds = (getattr(policy, "meta", None) or {}).get("dataset", {})
    codec = str(meta_ds.get("codec") or (prov or {}).get("codec", ""))
    identity = {"kind": "checkpoint", "path": str(Path(getattr(policy, "path", path)).resolve())}
    for attr in ("step", "sha256", "fingerprint", "mode"):
        if getattr(policy, attr, None) is not None:
            identity[attr] = getattr(policy, attr)
    from wam4d.envs.simulators import check_state_convention, of_dataset

    benchmark = of_dataset(prov, int(getattr(policy, "action_dim", 0) or 0), path)
    check_state_convention(prov, dataset, f"eval.checkpoint {path}")
    return PolicyInfo(tasks=tuple(policy.tasks), camera=camera_name(key, prov), camera_key=key,
                      image_size=size, dataset_root=dataset if prov is not None else "",
                      codec=codec, demo_seeds=seeds, identity=identity, benchmark=benchmark,
                      demo_scenes=_demo_scenes(prov, benchmark))


def lerobot_info(policy: Any, path: str, dataset_override: str = "") -> PolicyInfo:
    """Facts about a loaded LeRobot policy, its training data read from ``train_config.json``
    and the dataset's wam4d collect provenance (``eval.dataset`` overrides the dataset)."""
    from wam4d.envs.simulators import check_state_convention, of_dataset
    from wam4d.eval.lerobot_policy import STATE_KEY, identity, training_dataset
    from wam4d.store.dataset_meta import read_info

    folder = policy.folder
    if dataset_override and not Path(dataset_override).exists():
        raise Wam4dError(f"eval.dataset: {dataset_override} does not exist")
    dataset = dataset_override or training_dataset(folder)
    prov, seeds = _dataset_facts(dataset)
    _, h, w = policy.image_shape
    if h != w:
        raise Wam4dError(f"{folder}: trained on {h}x{w} frames; simulator rendering is square")
    where = f"eval.checkpoint {path}"
    if prov is not None:
        if int(prov.get("image_size", h)) != h:
            raise Wam4dError(f"{where}: the policy reads {h} px frames but dataset {dataset} holds "
                             f"{prov['image_size']} px; set eval.dataset to its training dataset")
        feats = read_info(dataset).get("features", {})
        if policy.image_key not in feats:
            raise Wam4dError(f"{where}: the policy reads {policy.image_key}, which dataset {dataset} "
                             "does not hold; set eval.dataset to its training dataset")
        state = feats.get(STATE_KEY, {}).get("shape", [0])
        if policy.state_dim and int(state[0]) != policy.state_dim:
            raise Wam4dError(f"{where}: the policy's {STATE_KEY} has {policy.state_dim} values, dataset "
                             f"{dataset}'s {state[0]}; set eval.dataset to its training dataset")
    benchmark = of_dataset(prov, policy.action_dim, where)
    check_state_convention(prov, dataset, where)
    return PolicyInfo(tasks=tuple((prov or {}).get("tasks", ())),
                      camera=camera_name(policy.image_key, prov), camera_key=policy.image_key,
                      image_size=h, dataset_root=dataset if prov is not None else "",
                      codec=str((prov or {}).get("codec", "")), demo_seeds=seeds,
                      identity=identity(folder, policy.doc), benchmark=benchmark,
                      demo_scenes=_demo_scenes(prov, benchmark))


def check_request(info: PolicyInfo, tasks: tuple[str, ...], camera: str, where: str,
                  benchmark: str = "") -> tuple[str, ...]:
    """Requested benchmark (empty = the policy's), tasks (empty = the policy's) and camera
    checked against the policy."""
    from wam4d.envs.simulators import ACTION_DIMS, LABELS, check_tasks

    if benchmark and benchmark != info.benchmark:
        raise Wam4dError(f"{where}: eval.benchmark={benchmark} but the policy was trained on "
                         f"{LABELS[info.benchmark]} ({ACTION_DIMS[info.benchmark]}-d actions, dataset "
                         f"{info.dataset_root or 'unknown'}); a checkpoint is evaluated on its own "
                         "benchmark: leave eval.benchmark empty")
    tasks = tuple(tasks) or info.tasks
    if not tasks:
        raise Wam4dError(f"{where}: no tasks to evaluate; set eval.tasks (e.g. [reach-v3])")
    check_tasks(info.benchmark, tasks, where)
    if info.tasks:
        other = [t for t in tasks if t not in info.tasks]
        if other:
            raise Wam4dError(f"{where}: the policy was trained on {', '.join(info.tasks)}, not on "
                             f"{', '.join(other)}; choose eval.tasks among those")
    if camera and camera not in (info.camera, info.camera_key):
        raise Wam4dError(f"{where}: the policy sees camera {info.camera_key!r}, not {camera!r}; "
                         f"leave eval.camera empty or set it to {info.camera}")
    return tasks


def repeated_scenes(info: PolicyInfo, seeds: list[int]) -> str:
    """A warning when evaluation seeds start in fewer scenes than there are episodes ('' if not).

    LIBERO has 50 fixed scenes per task, so episode k and k + 50 start in the same scene; their
    outcomes are not independent draws, and an interval that counts them as such is too narrow.
    """
    if info.benchmark != "libero":
        return ""
    from wam4d.envs.libero import N_INIT_SCENES, scene_ids

    distinct = len(scene_ids(seeds))
    if distinct >= len(seeds):
        return ""
    return (f"{len(seeds)} episodes per task start in only {distinct} LIBERO scenes (seed mod "
            f"{N_INIT_SCENES}): episodes {N_INIT_SCENES} apart replay a scene, so the success "
            f"intervals, which count episodes as independent, are too narrow; use at most "
            f"{N_INIT_SCENES} episodes per task for LIBERO's protocol")


def check_seeds(info: PolicyInfo, tasks: tuple[str, ...], seeds: list[int]) -> None:
    """Evaluation episodes must not start in a demonstration's scene (or a tried demo seed's).

    Meta-World: a seed is a scene. LIBERO: evaluation runs on the 50 fixed scenes per task
    (seed mod 50); demonstrations start in sampled placements, so only a dataset collected in
    the fixed scenes can clash.
    """
    for task in tasks:
        demo = info.demo_seeds.get(task, [])
        if info.benchmark == "libero":
            from wam4d.envs.libero import N_INIT_SCENES, scene_ids

            clash_scenes = sorted(scene_ids(seeds) & scene_ids(demo, info.demo_scenes),
                                  key=lambda s: int(s.split(":")[1]))
            if clash_scenes:
                used = sorted({int(s) % N_INIT_SCENES for s in demo})
                raise Wam4dError(
                    f"evaluation seeds of {task} start in LIBERO scenes {', '.join(clash_scenes[:5])} "
                    f"(seed mod {N_INIT_SCENES}), which demonstrations in {info.dataset_root} started "
                    f"in (scenes {used[:10]}{' ...' if len(used) > 10 else ''}); collect the "
                    "demonstrations again (new datasets start in sampled placements) or choose "
                    "eval.seed and eval.episodes_per_task to avoid those scenes")
            continue
        clash = sorted(set(seeds) & set(demo))
        if clash:
            raise Wam4dError(
                f"evaluation seeds {clash[:5]} of {task} were used for demonstrations in "
                f"{info.dataset_root}; raise eval.seed above {max(demo)}")
