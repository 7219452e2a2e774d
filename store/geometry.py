"""A clip's simulator geometry as a teacher reads it (numpy only; the sidecar that stores it
is :mod:`wam4d.store.sidecar`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SIDECAR_NAME = "geometry.zarr"  # the sidecar's folder, beside the dataset it describes


def episode_key(index: int) -> str:
    """The sidecar group of episode ``index``."""
    return f"episode_{index:06d}"


@dataclass
class ClipGeometry:
    """Simulator geometry of a clip (frames aligned with ``Clip.frame_ids``)."""

    depth: np.ndarray  # [F, H, W] float32, metric z-depth
    segmentation: np.ndarray  # [F, H, W] int, body id, -1 = none
    K: np.ndarray  # [3, 3]
    T_world_cam: np.ndarray  # [F, 4, 4] camera-to-world, OpenCV axes
    body_pos: np.ndarray  # [F, B, 3]
    body_quat: np.ndarray  # [F, B, 4] (w, x, y, z)
