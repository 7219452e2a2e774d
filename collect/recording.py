"""One recorded episode before it is written, and how a frame of it is captured.

Both benchmarks record the same things per frame: the camera images, and for
the geometry sidecar depth, segmentation, camera poses and body poses, all of
the simulator state the frame shows. :func:`capture_frame` is that capture,
whether it runs inside the control loop (Meta-World) or over stored simulator
states after the episode (LIBERO, see ``collect/libero.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wam4d.config import CollectConfig
from wam4d.store.dataset_meta import PRIVILEGED_STATE_KEY, camera_key

STATE_KEY = "observation.state"
ENV_STATE_KEY = PRIVILEGED_STATE_KEY  # the privileged observation, outside ``observation.*``
ACTION_KEY = "action"


@dataclass
class Recording:
    """One episode as recorded: per-frame images, sidecar geometry and dataset columns."""

    cameras: tuple[str, ...]
    images: dict[str, list[np.ndarray]] = field(default_factory=dict)
    depth: dict[str, list[np.ndarray]] = field(default_factory=dict)
    segmentation: dict[str, list[np.ndarray]] = field(default_factory=dict)
    poses: dict[str, list[np.ndarray]] = field(default_factory=dict)
    body_pos: list[np.ndarray] = field(default_factory=list)
    body_quat: list[np.ndarray] = field(default_factory=list)
    columns: dict[str, list[np.ndarray]] = field(default_factory=dict)  # feature key -> per-frame values
    success: bool = False
    info: dict[str, Any] = field(default_factory=dict)  # extra fields for the slot's done marker

    def __post_init__(self) -> None:
        for store in (self.images, self.depth, self.segmentation, self.poses):
            for cam in self.cameras:
                store.setdefault(cam, [])

    @property
    def length(self) -> int:
        return len(self.columns.get(ACTION_KEY, []))

    def add(self, values: dict[str, np.ndarray]) -> None:
        """Append one frame's dataset columns (feature key -> value)."""
        for key, value in values.items():
            self.columns.setdefault(key, []).append(value)


def capture_frame(rec: Recording, task: Any, cfg: CollectConfig) -> None:
    """Render every camera of the current simulator state (and its sidecar geometry) into ``rec``."""
    for cam in rec.cameras:
        rec.images[cam].append(task.render(cam))
        if cfg.sidecar:
            rec.depth[cam].append(task.render_depth(cam))
            rec.segmentation[cam].append(task.render_segmentation(cam))
            rec.poses[cam].append(task.camera_geometry(cam).T_world_cam)
    pos, quat = task.body_poses()
    rec.body_pos.append(pos)
    rec.body_quat.append(quat)


def image_features(cfg: CollectConfig) -> dict[str, Any]:
    """The dataset's camera features (square RGB at ``cfg.image_size``)."""
    size = cfg.image_size
    return {camera_key(cam): {"dtype": "image" if cfg.codec == "png" else "video",
                              "shape": (size, size, 3), "names": ["height", "width", "channels"]}
            for cam in cfg.cameras}


def camera_table(task: Any, cameras: tuple[str, ...]) -> dict[str, Any]:
    """Provenance's camera table: dataset key, intrinsics and (current) camera-to-world pose."""
    out = {}
    for cam in cameras:
        geo = task.camera_geometry(cam)
        out[cam] = {"key": camera_key(cam), "K": geo.K.tolist(), "T_world_cam": geo.T_world_cam.tolist()}
    return out
