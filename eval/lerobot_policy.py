"""LeRobot pretrained policies (what ``lerobot-train`` writes) behind wam4d's policy interface.

``eval.policy=lerobot`` with ``eval.checkpoint`` = a ``pretrained_model`` folder (or a
checkpoint step folder, or a ``lerobot-train`` output directory: its ``checkpoints/last``)
runs any LeRobot policy in wam4d's rollouts and perturbation suites. The policy is built
with LeRobot's own loading code and fed through its own saved pre- and post-processor
pipelines; wam4d only converts its observation (uint8 [H, W, 3] render at the dataset's
resolution, the proprioceptive state, the instruction) into LeRobot's batch format
(float [1, 3, H, W] in [0, 1], float [1, D], ``task``), as ``lerobot-eval`` does for gym
environments.

A LeRobot policy keeps its own observation history and action queue (``n_obs_steps``,
``n_action_steps``), so it is asked every step: wam4d sees a chunk-1 policy whose ``reset``
clears those queues, one copy per episode slot. Sampling noise comes from torch's global
generator, which is seeded per call from wam4d's per-(episode, step) seed, so an episode is a
function of its seed.

A policy whose inputs include ``observation.environment_state`` (the simulator's object and
goal positions that wam4d datasets record) is refused: no learned policy reads privileged
state here.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from wam4d.errors import Wam4dError
from wam4d.store.dataset_meta import IMAGE_PREFIX, LEGACY_PRIVILEGED_KEY
from wam4d.train.lerobot_anchor import STATE_KEY, anchor_features_json

PRIVILEGED_KEY = LEGACY_PRIVILEGED_KEY  # where older wam4d datasets kept the privileged state
ACTION_KEY = "action"
# The files of a pretrained-policy folder that wam4d reads (lerobot 0.4: processors saved beside).
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
PROCESSOR_FILES = ("policy_preprocessor.json", "policy_postprocessor.json")
TRAIN_CONFIG_FILE = "train_config.json"

FOLDER_HINT = ("a LeRobot pretrained-policy folder: lerobot-train writes it as "
               "<output_dir>/checkpoints/<step>/pretrained_model (or checkpoints/last/pretrained_model); "
               "a `wam4d train --train.trainer=lerobot` run folder holds it under lerobot/")


def resolve_folder(path: str | Path) -> Path:
    """The ``pretrained_model`` folder that ``path`` names: the folder itself, a checkpoint step
    folder holding one, or a lerobot-train output directory (its last checkpoint)."""
    path = Path(path)
    if not path.exists():
        raise Wam4dError(f"eval.checkpoint: {path} not found; set it to {FOLDER_HINT}")
    last = Path("checkpoints") / "last" / "pretrained_model"
    # the folder, a step folder, a lerobot-train output_dir, a `wam4d train --train.trainer=lerobot` run
    for folder in (path, path / "pretrained_model", path / last, path / "lerobot" / last):
        if (folder / CONFIG_FILE).is_file():
            break
    else:
        raise Wam4dError(f"eval.checkpoint: {path} has no {CONFIG_FILE}; set it to {FOLDER_HINT}")
    missing = [name for name in (WEIGHTS_FILE, *PROCESSOR_FILES) if not (folder / name).is_file()]
    if missing:
        fix = (" (a policy saved without its processors, by lerobot before 0.4, can be converted with "
               "`python -m lerobot.processor.migrate_policy_normalization`)"
               if any(m in PROCESSOR_FILES for m in missing) else "")
        raise Wam4dError(f"eval.checkpoint: {folder} lacks {', '.join(missing)}; it must be {FOLDER_HINT}"
                         f"{fix}")
    return folder.resolve()


def model_folder_name(path: Path) -> str:
    """The default model name of a LeRobot policy path: the lerobot-train run's folder name,
    with the step when a numbered checkpoint is named (``anchor-s0``, ``anchor-s0-002000``)."""
    parts = list(path.parts)
    if parts and parts[-1] == "pretrained_model":
        parts.pop()
    if len(parts) >= 2 and parts[-1] == "lerobot":  # the lerobot folder of a wam4d run: the run's name
        parts.pop()
    if len(parts) >= 3 and parts[-2] == "checkpoints":
        run, step = parts[-3], parts[-1]
        if run == "lerobot" and len(parts) >= 4:  # inside a wam4d run folder: that folder's name
            run = parts[-4]
        return run if step == "last" else f"{run}-{step}"
    return parts[-1] if parts else "model"


def _features(doc: dict[str, Any], name: str) -> dict[str, dict[str, Any]]:
    return {str(k): dict(v) for k, v in (doc.get(name) or {}).items()}


def check_features(doc: dict[str, Any], where: Path) -> tuple[str, list[int], int, int]:
    """(image key, image shape [3, H, W], state size (0 = none), action size) of a policy
    config; refuses inputs wam4d cannot give a learned policy, privileged state first."""
    inputs, outputs = _features(doc, "input_features"), _features(doc, "output_features")
    if not inputs:
        raise Wam4dError(f"{where}: lists no input_features; train the policy with lerobot-train, "
                         "which records them")
    images = {k: f for k, f in inputs.items() if f.get("type") == "VISUAL"}
    states = {k: f for k, f in inputs.items() if f.get("type") == "STATE"}
    first = next(iter(images.items()), (f"{IMAGE_PREFIX}corner3", {"shape": [3, 64, 64]}))
    fix_json = anchor_features_json(first[0], list(first[1].get("shape", [3, 64, 64])),
                                    int((states.get(STATE_KEY) or {"shape": [8]})["shape"][0]))
    if PRIVILEGED_KEY in inputs or any(f.get("type") == "ENV" for f in inputs.values()):
        raise Wam4dError(
            f"{where}: the policy reads {PRIVILEGED_KEY} (the simulator's object and goal positions, "
            "privileged state that wam4d datasets record for analyses), so its results would not be "
            "those of a policy that sees; train it without, by restricting its inputs to the camera "
            f"and the proprioceptive state: lerobot-train ... --policy.input_features='{fix_json}' "
            "(eval/README.md, 'LeRobot policies')")
    other = sorted(set(inputs) - set(images) - set(states))
    if other or set(states) - {STATE_KEY}:
        raise Wam4dError(f"{where}: input features {', '.join(other or sorted(set(states) - {STATE_KEY}))}: "
                         f"wam4d's rollouts give a policy one camera image and {STATE_KEY} only")
    if len(images) != 1:
        raise Wam4dError(f"{where}: the policy reads {len(images)} cameras "
                         f"({', '.join(images) or 'none'}); wam4d's rollouts render one")
    key, feat = next(iter(images.items()))
    shape = [int(s) for s in feat.get("shape", ())]
    if not key.startswith(IMAGE_PREFIX) or len(shape) != 3 or shape[0] != 3:
        raise Wam4dError(f"{where}: image feature {key} {shape}: expected {IMAGE_PREFIX}<camera> "
                         "with an RGB shape [3, H, W]")
    action = outputs.get(ACTION_KEY)
    if action is None or len(action.get("shape", ())) != 1:
        raise Wam4dError(f"{where}: output_features hold no 1-d {ACTION_KEY!r}")
    state_dim = int(states[STATE_KEY]["shape"][0]) if STATE_KEY in states else 0
    return key, shape, state_dim, int(action["shape"][0])


def read_config(folder: Path) -> dict[str, Any]:
    """The policy's ``config.json`` (plain JSON: read and checked before lerobot is imported)."""
    try:
        return dict(json.loads((folder / CONFIG_FILE).read_text()))
    except ValueError as err:
        raise Wam4dError(f"{folder / CONFIG_FILE}: not readable JSON ({err})") from None


def _sha256(path: Path) -> str:
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def identity(folder: Path, doc: dict[str, Any]) -> dict[str, Any]:
    """What names the policy: its folder, type, training step, the weights' sha256 and one
    sha256 over its config and processor files (normalisation statistics included)."""
    h = hashlib.sha256()
    files = [folder / CONFIG_FILE, *sorted(folder.glob("policy_*processor*"))]
    for path in files:
        h.update(path.name.encode() + b"\0" + _sha256(path).encode() + b"\n")
    out: dict[str, Any] = {"kind": "lerobot", "path": str(folder), "type": str(doc.get("type", "")),
                           "sha256": _sha256(folder / WEIGHTS_FILE), "files_sha256": h.hexdigest()}
    step = folder.parent.name
    if step.isdigit():
        out["step"] = int(step)
    return out


class LeRobotPolicy:
    """A LeRobot ``PreTrainedPolicy`` and its processors, asked once per environment step."""

    action_chunk = 1

    def __init__(self, folder: Path, device: str = "cpu") -> None:
        self.folder = folder
        self.doc = read_config(folder)
        self.image_key, self.image_shape, self.state_dim, self.action_dim = check_features(
            self.doc, folder / CONFIG_FILE)  # before lerobot is imported
        self.device = device
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        config = PreTrainedConfig.from_pretrained(str(folder))
        config.device = device
        config.pretrained_path = str(folder)
        try:  # strict: every weight of the model must be in the file
            self.model = get_policy_class(config.type).from_pretrained(str(folder), config=config,
                                                                       strict=True)
        except RuntimeError as err:
            raise Wam4dError(f"{folder / WEIGHTS_FILE}: does not fit its {CONFIG_FILE} ({err})") from None
        self.model.eval()
        self.preprocess, self.postprocess = make_pre_post_processors(
            config, pretrained_path=str(folder),
            preprocessor_overrides={"device_processor": {"device": device}})

    def reset(self, *, task: str = "", seed: int = 0) -> None:
        """A new episode: the policy's observation history and action queue are emptied."""
        self.model.reset()
        self.preprocess.reset()
        self.postprocess.reset()

    def observation(self, image: np.ndarray, state: np.ndarray, instruction: str) -> dict[str, Any]:
        """wam4d's observation as a LeRobot batch of one: the camera as float [1, 3, H, W] in
        [0, 1] (RGB, as LeRobot decodes dataset frames), the state as float [1, D], the task text."""
        import torch

        image = np.asarray(image)
        c, h, w = self.image_shape
        if image.dtype != np.uint8 or image.shape != (h, w, c):
            raise Wam4dError(f"{self.folder}: the policy's {self.image_key} is {h}x{w}x{c} uint8, the "
                             f"rollout rendered {image.shape} {image.dtype}; render at the training "
                             "dataset's resolution (eval.dataset)")
        pixels = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)
        batch: dict[str, Any] = {self.image_key: pixels[None], "task": [instruction]}
        if self.state_dim:
            state = np.asarray(state, dtype=np.float32).reshape(-1)
            if state.shape[0] != self.state_dim:
                raise Wam4dError(f"{self.folder}: the policy's {STATE_KEY} has {self.state_dim} values, "
                                 f"the rollout gives {state.shape[0]}")
            batch[STATE_KEY] = torch.from_numpy(state)[None]
        return batch

    def act(self, image: np.ndarray, state: np.ndarray, instruction: str, *, flow_steps: int = 0,
            seed: int = 0, **_: Any) -> np.ndarray:
        """The next action, [1, action size]. ``flow_steps`` does not apply: the policy's own
        config says how it samples (its identity records the config's hash)."""
        import torch

        batch = self.preprocess(self.observation(image, state, instruction))
        devices = [torch.device(self.device).index or 0] if self.device.startswith("cuda") else []
        with torch.random.fork_rng(devices=devices), torch.inference_mode():
            torch.manual_seed(int(seed))
            action = self.model.select_action(batch)
        action = self.postprocess(action)
        out = action.detach().to("cpu").float().numpy().reshape(1, -1)
        if out.shape[1] != self.action_dim:
            raise Wam4dError(f"{self.folder}: the policy returned {out.shape[1]} action values, its "
                             f"config declares {self.action_dim}")
        return out.astype(np.float32)


def load_lerobot_policy(path: str | Path, device: str = "cpu") -> LeRobotPolicy:
    """The LeRobot policy that ``path`` names (see :func:`resolve_folder`), checked first."""
    return LeRobotPolicy(resolve_folder(path), device)


def training_dataset(folder: Path) -> str:
    """The dataset root the policy was trained on, from ``train_config.json`` ('' if it has
    none). A relative root is taken from where lerobot-train ran: the run folder less its
    recorded (relative) ``output_dir``."""
    path = folder / TRAIN_CONFIG_FILE
    if not path.is_file():
        return ""
    try:
        doc = dict(json.loads(path.read_text()))
    except ValueError as err:
        raise Wam4dError(f"{path}: not readable JSON ({err})") from None
    ds = dict(doc.get("dataset") or {})
    if not ds.get("root"):
        if not ds.get("repo_id"):
            return ""
        from lerobot.utils.constants import HF_LEROBOT_HOME

        root = Path(HF_LEROBOT_HOME) / str(ds["repo_id"])
    else:
        root = Path(str(ds["root"]))
    out = Path(str(doc.get("output_dir") or ""))
    run = folder.parent.parent.parent  # <output_dir>/checkpoints/<step>/pretrained_model
    if (not root.is_absolute() and not root.exists() and folder.parent.parent.name == "checkpoints"
            and out.parts and not out.is_absolute() and run.parts[-len(out.parts):] == out.parts):
        root = Path(*run.parts[:-len(out.parts)]) / root
    if not root.exists():
        raise Wam4dError(f"{path}: the training dataset {ds.get('root') or ds.get('repo_id')} is not "
                         f"at {root}; set eval.dataset to its root")
    return str(root)
