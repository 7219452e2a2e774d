"""The simulator geometry sidecar: per-frame depth, segmentation, cameras, body poses.

Only a simulator can write it; the ``oracle`` teacher (exact trajectory fields)
and the ``geometric`` teacher (depth + intrinsics) read it. It lives beside
the LeRobotDataset it describes, at ``<dataset root>/geometry.zarr``, and its
frame indices are the dataset's own (frame ``i`` of episode ``e`` here is
frame ``i`` of episode ``e`` there).

Layout (zarr v3)::

    geometry.zarr/                      attrs: schema, cameras, image_size, body_names
      episode_000000/                   attrs: task, seed, length, complete (written last),
                                               body_names (only where this episode's scene has
                                               other bodies than the group's, as LIBERO tasks do)
        body_pos     [F, B, 3] float32  world position of every body
        body_quat    [F, B, 4] float32  world orientation (w, x, y, z)
        corner3/
          depth        [F, H, W] float32  metric z-depth of the upright image
          segmentation [F, H, W] int16    body id per pixel, -1 = nothing
          K            [3, 3]    float64  intrinsics (OpenCV, pixel centres at integers)
          T_world_cam  [F, 4, 4] float64  camera-to-world (OpenCV axes)

An episode group is written by one process and marked ``complete`` last;
readers ignore incomplete groups (a collect worker writes each episode's
group in its own part folder, and assembly copies complete groups only).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from wam4d.store.geometry import episode_key

SCHEMA = 1




@dataclass
class CameraFrames:
    """Geometry of one camera over an episode."""

    depth: np.ndarray  # [F, H, W] float32
    segmentation: np.ndarray  # [F, H, W] int16
    K: np.ndarray  # [3, 3]
    T_world_cam: np.ndarray  # [F, 4, 4]


@dataclass
class EpisodeGeometry:
    """Everything the sidecar knows about one episode."""

    task: str
    seed: int
    body_pos: np.ndarray  # [F, B, 3]
    body_quat: np.ndarray  # [F, B, 4]
    cameras: dict[str, CameraFrames]

    @property
    def length(self) -> int:
        return int(self.body_pos.shape[0])


class Sidecar:
    """Reader/writer of a geometry sidecar zarr group."""

    def __init__(self, root: zarr.Group, path: Path):
        self.root = root
        self.path = path

    @classmethod
    def create(cls, path: str | Path, *, cameras: list[str], image_size: int,
               body_names: list[str]) -> Sidecar:
        path = Path(path)
        root = zarr.open_group(str(path), mode="a", zarr_format=3)
        root.attrs.update({"schema": SCHEMA, "cameras": list(cameras), "image_size": int(image_size),
                           "body_names": list(body_names)})
        return cls(root, path)

    @classmethod
    def open(cls, path: str | Path) -> Sidecar:
        path = Path(path)
        if not (path / "zarr.json").exists():
            raise FileNotFoundError(
                f"{path}: no geometry sidecar here; collect the dataset with `wam4d collect` "
                "(collect.sidecar: true) or choose a teacher that needs no depth")
        root = zarr.open_group(str(path), mode="r", zarr_format=3)
        if root.attrs.get("schema") != SCHEMA:
            raise ValueError(f"{path}: sidecar schema {root.attrs.get('schema')} != {SCHEMA}; re-collect")
        return cls(root, path)

    @property
    def cameras(self) -> list[str]:
        return list(self.root.attrs["cameras"])

    @property
    def body_names(self) -> list[str]:
        return list(self.root.attrs["body_names"])

    def write_episode(self, key: str, geom: EpisodeGeometry) -> None:
        """Write one episode group under ``key`` (overwriting), marking it complete last."""
        g = self.root.create_group(key, overwrite=True)
        n = geom.length
        g.create_array("body_pos", data=geom.body_pos.astype(np.float32), chunks=(n, *geom.body_pos.shape[1:]))
        g.create_array("body_quat", data=geom.body_quat.astype(np.float32), chunks=(n, *geom.body_quat.shape[1:]))
        for cam, frames in geom.cameras.items():
            if frames.depth.shape[0] != n or frames.T_world_cam.shape[0] != n:
                raise ValueError(f"sidecar {key}/{cam}: {frames.depth.shape[0]} depth frames, "
                                 f"{frames.T_world_cam.shape[0]} poses, {n} body-pose frames")
            c = g.create_group(cam)
            hw = frames.depth.shape[1:]
            chunk = (min(n, 16), *hw)
            c.create_array("depth", data=frames.depth.astype(np.float32), chunks=chunk)
            c.create_array("segmentation", data=frames.segmentation.astype(np.int16), chunks=chunk)
            c.create_array("K", data=np.asarray(frames.K, dtype=np.float64))
            c.create_array("T_world_cam", data=frames.T_world_cam.astype(np.float64))
        g.attrs.update({"task": geom.task, "seed": int(geom.seed), "length": n, "complete": True})

    def set_episode_body_names(self, index: int, names: list[str]) -> None:
        """Record episode ``index``'s own body names where its scene differs from the group's."""
        if list(names) != self.body_names:
            self.root[episode_key(index)].attrs["body_names"] = list(names)

    def episode_body_names(self, index: int) -> list[str]:
        """Names of the bodies of episode ``index`` (the order of its body poses and segmentation ids)."""
        return list(self.root[episode_key(index)].attrs.get("body_names", self.body_names))

    def has_episode(self, key_or_index: str | int) -> bool:
        key = episode_key(key_or_index) if isinstance(key_or_index, int) else key_or_index
        try:
            g = self.root[key]
        except KeyError:
            return False
        return bool(g.attrs.get("complete", False))

    def episode(self, index: int, cameras: list[str] | None = None) -> EpisodeGeometry:
        """Read episode ``index`` (all cameras unless ``cameras`` is given)."""
        key = episode_key(index)
        if not self.has_episode(key):
            raise KeyError(f"{self.path}: episode {index} is missing or incomplete in the sidecar")
        g = self.root[key]
        cams = {}
        for cam in cameras or self.cameras:
            c = g[cam]
            cams[cam] = CameraFrames(depth=c["depth"][:], segmentation=c["segmentation"][:],
                                     K=c["K"][:], T_world_cam=c["T_world_cam"][:])
        return EpisodeGeometry(task=str(g.attrs["task"]), seed=int(g.attrs["seed"]),
                               body_pos=g["body_pos"][:], body_quat=g["body_quat"][:], cameras=cams)

    def episode_indices(self) -> list[int]:
        out = []
        for name in sorted(os.listdir(self.path)):
            if name.startswith("episode_") and self.has_episode(name):
                out.append(int(name.split("_")[1]))
        return out
