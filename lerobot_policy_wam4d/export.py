"""``wam4d export CHECKPOINT --to DIR``: a wam4d checkpoint as a LeRobot pretrained-policy folder.

The folder is what ``lerobot-train`` writes and ``lerobot-eval --policy.path=DIR`` reads:
``config.json`` (``type: wam4d``, a :class:`Wam4dConfig`), ``model.safetensors`` (the EMA weights
the policy uses, and the mean training frame) and the processor pipelines
``policy_preprocessor.json`` (rename, batch, device: the steps ``lerobot-eval`` overrides) and
``policy_postprocessor.json`` (to the CPU). Normalisation stays inside the policy, from the
statistics the checkpoint recorded, as in wam4d's own rollouts.

The conventions that turn a LeRobot environment's batch into wam4d's observation (which key holds
the camera, how its image is turned, how the state is laid out) are known here, per benchmark
(:data:`LEROBOT_CONVENTIONS`), and recorded in the config; the policy reads only the config.
``wam4d.models.policy.load_policy`` reads the folder too.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    PolicyProcessorPipeline,
    RenameObservationsProcessorStep,
)
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import (
    POLICY_POSTPROCESSOR_DEFAULT_NAME,
    POLICY_PREPROCESSOR_DEFAULT_NAME,
)

from lerobot_policy_wam4d.configuration_wam4d import Wam4dConfig
from lerobot_policy_wam4d.modeling_wam4d import Wam4dPolicy
from wam4d.envs.simulators import of_dataset
from wam4d.errors import Wam4dError
from wam4d.models.checkpoint import load_verified, resolve
from wam4d.models.exported import is_exported, read_record
from wam4d.progress import get_logger
from wam4d.store.dataset_meta import IMAGE_PREFIX, read_collect_provenance

log = get_logger("wam4d.export")

# How lerobot 0.4.4's own environments hand a policy what wam4d's rollouts give it, per
# benchmark. ``image_keys``: wam4d camera -> the batch key (lerobot.envs.utils.preprocess_observation);
# ``image_transform``: LeRobot frame -> wam4d's upright frame, per camera ("*": any other);
# ``state_index`` / ``state_previous``: wam4d's state from LeRobot's ``observation.state``.
LEROBOT_CONVENTIONS: dict[str, dict[str, Any]] = {
    # MetaworldEnv: one image ("pixels"), upright for corner2 only (it flips that camera, wam4d
    # flips every camera); agent_pos = hand xyz and gripper, which wam4d's state repeats one
    # step earlier (envs/metaworld.py proprio)
    "metaworld": {"image_keys": {"*": "observation.image"}, "rendered": ["corner2"],
                  "image_transform": {"corner2": "none", "*": "rot180"},
                  "state_size": 4, "state_index": [], "state_previous": True},
    # LiberoEnv + LiberoProcessorStep: agentview as image, the wrist as image2, both turned by
    # 180 degrees from robosuite's bottom-up frames: wam4d's upright view mirrored left-right
    # (envs/libero.py); the state is wam4d's (eef position, axis-angle, gripper fingers)
    "libero": {"image_keys": {"agentview": "observation.images.image",
                              "robot0_eye_in_hand": "observation.images.image2"},
               "image_transform": {"*": "hflip"},
               "state_size": 8, "state_index": [], "state_previous": False},
}


def _pick(table: dict[str, str], camera: str) -> str:
    return table.get(camera, table.get("*", ""))


def benchmark_of(meta: dict[str, Any], where: str) -> str:
    """The benchmark the checkpoint's dataset was collected in (its provenance, else its actions)."""
    root = str(meta["dataset"].get("root") or "")
    prov = read_collect_provenance(root) if root and Path(root).is_dir() else None
    return of_dataset(prov, int(meta["model_config"]["action_dim"]), where)


def conventions(meta: dict[str, Any], benchmark: str) -> dict[str, Any]:
    """The config fields that say how LeRobot's batch becomes wam4d's observation."""
    table = LEROBOT_CONVENTIONS[benchmark]
    camera = str(meta["dataset"]["camera"]).removeprefix(IMAGE_PREFIX)
    key = _pick(table["image_keys"], camera)
    if not key:
        raise Wam4dError(f"camera {camera}: LeRobot's {benchmark} environment renders no such camera "
                         f"({', '.join(table['image_keys'])})")
    rendered = table.get("rendered")
    if rendered and camera not in rendered:
        log.warning("the policy was trained on camera %s; LeRobot's %s environment renders %s",
                    camera, benchmark, ", ".join(rendered))
    return {"image_key": key, "image_transform": _pick(table["image_transform"], camera),
            "state_index": list(table["state_index"]), "state_previous": bool(table["state_previous"]),
            "benchmark": benchmark, "state_size": int(table["state_size"])}


def make_config(state: dict[str, Any], source: Path, sha256: str, **fields: Any) -> Wam4dConfig:
    """The exported policy's config: LeRobot's features, the conventions and the record."""
    meta = state["meta"]
    where = f"{source}"
    conv = conventions(meta, benchmark_of(meta, where))
    h, w = (int(v) for v in meta["dataset"]["frame_hw"])
    mean = state.get("mean_frame")
    record = {"meta": meta, "step": int(state["step"]),
              "frame_stride": int(state["config"]["frame_stride"]),
              "source": {"path": str(source.resolve()), "sha256": sha256},
              "mean_frame_shape": list(mean.shape) if mean is not None else []}
    inputs = {conv["image_key"]: PolicyFeature(FeatureType.VISUAL, (3, h, w)),
              "observation.state": PolicyFeature(FeatureType.STATE, (conv.pop("state_size"),))}
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (int(meta["model_config"]["action_dim"]),))}
    return Wam4dConfig(input_features=inputs, output_features=outputs, device="cpu",
                       push_to_hub=False, checkpoint=record, **conv, **fields)


def processors(device: str = "cpu") -> tuple[PolicyProcessorPipeline, PolicyProcessorPipeline]:
    """The pipelines lerobot-eval runs around the policy (it overrides the rename and device steps)."""
    pre = PolicyProcessorPipeline[dict[str, Any], dict[str, Any]](
        steps=[RenameObservationsProcessorStep(rename_map={}), AddBatchDimensionProcessorStep(),
               DeviceProcessorStep(device=device)],
        name=POLICY_PREPROCESSOR_DEFAULT_NAME)
    post = PolicyProcessorPipeline(
        steps=[DeviceProcessorStep(device="cpu")], name=POLICY_POSTPROCESSOR_DEFAULT_NAME,
        to_transition=policy_action_to_transition, to_output=transition_to_policy_action)
    return pre, post


def _check_target(to: Path, overwrite: bool) -> None:
    """Refuse an existing ``to`` unless ``overwrite`` and it is a folder this export wrote."""
    if not to.exists():
        return
    if not overwrite:
        raise Wam4dError(f"--to {to}: exists; pass --overwrite to replace it")
    if not is_exported(to):
        raise Wam4dError(f"--to {to}: exists and is not a folder `wam4d export` wrote; not replaced")
    read_record(to)  # refuses another policy's folder


def export(checkpoint: str | Path, to: str | Path, *, overwrite: bool = False,
           n_action_steps: int = 0, flow_steps: int = 10) -> Path:
    """Write ``checkpoint`` (a run folder or a ``step_*.pt``) as a LeRobot policy folder ``to``."""
    to = Path(to)
    _check_target(to, overwrite)
    source = resolve(checkpoint)
    state, sha256 = load_verified(source)
    config = make_config(state, source, sha256, n_action_steps=n_action_steps, flow_steps=flow_steps)
    policy = Wam4dPolicy(config)
    weights = state["ema"] if state.get("ema") is not None else state["model"]
    policy.model.load_state_dict(weights)
    if state.get("mean_frame") is not None:
        policy.mean_frame.copy_(torch.as_tensor(state["mean_frame"]))
    to.parent.mkdir(parents=True, exist_ok=True)
    # a folder of this export's own (never a name someone else may hold), renamed when complete
    tmp = Path(tempfile.mkdtemp(dir=to.parent, prefix=f".{to.name}.partial-"))
    try:
        policy.save_pretrained(tmp)
        for pipeline in processors():
            pipeline.save_pretrained(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if to.exists():
        _check_target(to, overwrite)  # again: it may have appeared while writing
        shutil.rmtree(to)
    os.replace(tmp, to)
    log.info("exported %s (step %d) to %s: lerobot-eval --policy.path=%s "
             "--env.discover_packages_path=lerobot_policy_wam4d", source, config.checkpoint["step"],
             to, to)
    return to
