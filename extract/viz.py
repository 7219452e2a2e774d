"""``wam4d extract viz``: look at one episode's trajectory field.

Writes, for the first clip of the episode and each camera view,

- ``tracks_<view>.png``: a few frames with the 2D tracks of the first frame's
  query points drawn over them (colour = where the point started, solid where
  the teacher sees the point, faded where it is occluded or lost);
- ``trajectories_<view>.ply``: the 3D trajectories as a line set (one polyline
  per query point, coloured by clip time) in the first frame's camera
  coordinates (metres), and ``scene_<view>.ply``: the first frame as an RGB-D
  point cloud in the same coordinates (metric fields only).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from wam4d.config import ExtractConfig
from wam4d.errors import Wam4dError
from wam4d.extract.fields import FieldTeacher, TrajectoryField
from wam4d.extract.job import make_plan

PANELS = 4


def _colours(uv: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A colour per query point from its starting position (hue across, brightness down)."""
    import matplotlib

    h, w = size
    hsv = np.stack([uv[:, 0] / w, np.full(len(uv), 0.85), 0.55 + 0.45 * uv[:, 1] / h], -1)
    return matplotlib.colors.hsv_to_rgb(hsv)


def draw_tracks(frames: np.ndarray, fld: TrajectoryField, path: Path, title: str, step: int = 2) -> Path:
    """PNG of ``PANELS`` frames with the first frame's tracks up to each frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(frames)
    shown = np.unique(np.linspace(0, n - 1, min(PANELS, n)).round().astype(int))
    h, w = fld.image_size
    grid = fld.query_uv
    xs, ys = np.unique(grid[:, 0]), np.unique(grid[:, 1])
    every = np.isin(grid[:, 0], xs[::step]) & np.isin(grid[:, 1], ys[::step])  # a sparser grid
    sel = np.flatnonzero(fld.valid[0] & every)
    colours = _colours(grid[sel], (h, w))
    tracks, vis = fld.tracks_uv[0, sel], fld.visible[0, sel]
    fig, axes = plt.subplots(1, len(shown), figsize=(3.2 * len(shown), 3.4), squeeze=False)
    for ax, t in zip(axes[0], shown, strict=True):
        ax.imshow(frames[t])
        for i in range(len(sel)):
            ax.plot(tracks[i, :t + 1, 0], tracks[i, :t + 1, 1], color=colours[i], lw=0.8,
                    alpha=0.9 if vis[i, t] else 0.25)
        ax.scatter(tracks[:, t, 0], tracks[:, t, 1], s=3, c=colours, alpha=np.where(vis[:, t], 1.0, 0.25))
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_title(f"frame {t}")
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def export_ply(fld: TrajectoryField, frames: np.ndarray, depth: np.ndarray | None, K: np.ndarray | None,
               traj_path: Path, scene_path: Path | None) -> list[Path]:
    """Line set of the first frame's 3D trajectories and (with depth) the RGB-D point cloud."""
    import matplotlib
    import open3d as o3d

    pos = fld.positions()[0][fld.valid[0]] * (fld.scale if fld.metric else 1.0)  # [P, T, 3]
    p, t = pos.shape[:2]
    lines = (np.arange(p)[:, None] * t + np.arange(t - 1)[None]).reshape(-1)
    ls = o3d.geometry.LineSet()
    ls.points = o3d.utility.Vector3dVector(pos.reshape(-1, 3))
    ls.lines = o3d.utility.Vector2iVector(np.stack([lines, lines + 1], -1))
    ls.colors = o3d.utility.Vector3dVector(np.tile(matplotlib.colormaps["viridis"](
        np.linspace(0, 1, max(t - 1, 1)))[:, :3], (p, 1)))
    written = []
    if o3d.io.write_line_set(str(traj_path), ls):
        written.append(traj_path)
    if scene_path is not None and depth is not None and K is not None:
        h, w = depth.shape
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(frames[0])), o3d.geometry.Image(depth.astype(np.float32)),
            depth_scale=1.0, depth_trunc=float(np.nanmax(depth)) + 1.0, convert_rgb_to_intensity=False)
        intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        cloud = o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intr)
        if o3d.io.write_point_cloud(str(scene_path), cloud):
            written.append(scene_path)
    return written


def visualise(cfg: ExtractConfig, episode: int, out: Path) -> list[Path]:
    """Draw and export the first clip of ``episode`` for every view; returns the files written."""
    plan = make_plan(cfg)
    teacher = plan.teacher
    if not isinstance(teacher, FieldTeacher):
        raise Wam4dError(f"extract.teacher={teacher.name}: this teacher has no trajectory field to "
                         "draw; use --extract.teacher=geometric (or oracle)")
    if not 0 <= episode < len(plan.clips):
        raise Wam4dError(f"--episode {episode}: the dataset has episodes 0..{len(plan.clips) - 1}")
    out.mkdir(parents=True, exist_ok=True)
    written = []
    ids = plan.clips[episode][0]
    for view in plan.views:
        clip = plan.clip(episode, view, ids)
        fld = teacher.field(clip)
        tag = view.replace("/", "_")
        title = (f"episode {episode}, {view}, frames {ids[0]}-{ids[-1]}, teacher {teacher.name} "
                 f"({'3D' if fld.metric else 'image plane'})")
        written.append(draw_tracks(clip.frames, fld, out / f"tracks_{tag}.png", title))
        g = clip.geometry
        written += export_ply(fld, clip.frames, None if g is None or not fld.metric else g.depth[0],
                              None if g is None else np.asarray(g.K), out / f"trajectories_{tag}.ply",
                              out / f"scene_{tag}.ply")
    return written


def cli_viz(section: ExtractConfig, store: object, args: argparse.Namespace) -> int:
    """Handler of ``wam4d extract viz`` (``store`` is not used: nothing is written to a cache)."""
    out = Path(args.out) if getattr(args, "out", None) else Path(section.output).with_name(
        Path(section.output).name + "_viz") / f"episode_{args.episode:06d}"
    for path in visualise(section, int(args.episode), out):
        print(path)
    return 0
