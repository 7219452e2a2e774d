"""Provenance a collected dataset records about itself (read by every later stage).

``wam4d collect`` writes ``<dataset root>/meta/wam4d_collect.json``. A LeRobot
dataset from elsewhere has no such file; readers then fall back to the
dataset's own ``meta/info.json`` (see :func:`read_info`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

COLLECT_PROVENANCE = Path("meta") / "wam4d_collect.json"


def read_collect_provenance(root: str | Path) -> dict[str, Any] | None:
    """The collect stage's provenance of ``root``, or None for foreign datasets."""
    path = Path(root) / COLLECT_PROVENANCE
    if not path.exists():
        return None
    return json.loads(path.read_text())


def read_info(root: str | Path) -> dict[str, Any]:
    """LeRobot's ``meta/info.json`` (fps, features, episode and frame counts)."""
    path = Path(root) / "meta" / "info.json"
    if not path.exists():
        raise FileNotFoundError(f"{root}: not a LeRobot dataset (no meta/info.json); "
                                "create it with `wam4d collect` or point to a LeRobot v3 dataset root")
    return json.loads(path.read_text())


IMAGE_PREFIX = "observation.images."
# The simulator's privileged state (object and goal positions): outside LeRobot's ``observation.*``
# namespace, so that a stock LeRobot policy trained on a wam4d dataset never takes it as an input
# (lerobot's ``dataset_to_policy_features`` skips keys that are neither observation nor action).
PRIVILEGED_STATE_KEY = "privileged.environment_state"
# Where datasets collected before that kept it: LeRobot reads this key as an ENV input.
LEGACY_PRIVILEGED_KEY = "observation.environment_state"


def camera_key(name: str) -> str:
    """Dataset feature key of simulator camera ``name`` (``corner3`` -> ``observation.images.corner3``)."""
    return name if name.startswith(IMAGE_PREFIX) else f"{IMAGE_PREFIX}{name}"


def camera_name(key: str, collect: dict[str, Any] | None = None) -> str:
    """Simulator camera name of dataset key (or name) ``key``: from the collect provenance's
    camera table when there is one, else the key without its prefix."""
    for name, cam in ((collect or {}).get("cameras") or {}).items():
        if cam.get("key") == key or name == key:
            return str(name)
    return key.removeprefix(IMAGE_PREFIX)


def camera_keys(info: dict[str, Any]) -> list[str]:
    """Image/video feature keys of a dataset, in declaration order."""
    return [k for k, f in info["features"].items() if f.get("dtype") in ("video", "image")]
