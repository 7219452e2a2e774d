"""A checkpoint exported as a LeRobot pretrained-policy folder (``wam4d export``), read back as
the checkpoint contents :class:`wam4d.models.policy.Policy` needs, without LeRobot.

``config.json`` (``type: wam4d``) holds the checkpoint's record under ``checkpoint`` (meta,
step, frame stride, the source checkpoint and its SHA-256); ``model.safetensors`` holds the EMA
weights under ``model.`` and the mean training frame as ``mean_frame``, as LeRobot's
``Wam4dPolicy`` (``lerobot_policy_wam4d``) saves its module."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from wam4d.errors import Wam4dError

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
TYPE = "wam4d"
MODEL_PREFIX = "model."
MEAN_FRAME = "mean_frame"


def is_exported(path: str | Path) -> bool:
    """Whether ``path`` is a pretrained-policy folder (a config, not a wam4d run's checkpoints);
    :func:`read_record` then refuses one of another policy type."""
    path = Path(path)
    return (path / CONFIG_FILE).is_file() and not (path / "checkpoints").is_dir()


def read_record(folder: Path) -> dict[str, Any]:
    """The checkpoint's record in ``folder``'s ``config.json`` (refuses another policy type)."""
    try:
        doc = json.loads((folder / CONFIG_FILE).read_text())
    except ValueError as err:
        raise Wam4dError(f"{folder / CONFIG_FILE}: not readable JSON ({err})") from None
    if doc.get("type") != TYPE or not isinstance(doc.get("checkpoint"), dict):
        raise Wam4dError(f"{folder / CONFIG_FILE}: a {doc.get('type')!r} policy, not one that "
                         "`wam4d export` wrote (type 'wam4d' with its checkpoint record)")
    return dict(doc["checkpoint"])


def load_exported(folder: str | Path, device: str = "cpu") -> dict[str, Any]:
    """The checkpoint contents a :class:`~wam4d.models.policy.Policy` is built from."""
    from safetensors.torch import load_file

    folder = Path(folder)
    record = read_record(folder)
    if not (folder / WEIGHTS_FILE).is_file():
        raise Wam4dError(f"{folder}: lacks {WEIGHTS_FILE}; export the checkpoint again")
    tensors = load_file(str(folder / WEIGHTS_FILE), device=str(device))
    weights = {k.removeprefix(MODEL_PREFIX): v for k, v in tensors.items() if k.startswith(MODEL_PREFIX)}
    return {"meta": record["meta"], "ema": weights, "step": int(record["step"]),
            "config": {"frame_stride": int(record["frame_stride"])},
            "mean_frame": tensors.get(MEAN_FRAME)}
