"""Visual perturbations edited into the MuJoCo model: camera, light and background.

Each one starts from the pristine values recorded by
:func:`wam4d.eval.perturb.pristine`, so applying it after every reset is
idempotent, and its random draws do not depend on the level (see
:mod:`wam4d.eval.perturb`): a higher level scales the same change.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from wam4d.eval.perturb import Perturbation, pristine, texture_slice, upload_textures

# Bodies that make up the scene behind the task: floor (world), table, walls.
BACKGROUND_BODIES = ("world", "tablelink", "RetainingWall")


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix for ``angle`` radians about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, np.float64)
    a = a / (np.linalg.norm(a) + 1e-12)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    import mujoco

    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, np.float64))
    return out.reshape(3, 3)


def mat_to_quat(mat: np.ndarray) -> np.ndarray:
    import mujoco

    out = np.zeros(4)
    mujoco.mju_mat2Quat(out, np.asarray(mat, np.float64).reshape(9))
    return out


def _signed(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` draws with random sign and magnitude in [0.5, 1]."""
    return rng.uniform(0.5, 1.0, size=n) * rng.choice([-1.0, 1.0], size=n)


class CameraPose(Perturbation):
    """Orbits the camera about the point it looks at, changes its distance and field of view."""

    name = "camera"
    fields = "model.cam_pos, model.cam_quat, model.cam_fovy"
    levels_doc = ("per level up to: 4 deg azimuth and 2 deg elevation about the viewed table point, "
                  "4 % distance, 2 deg field of view (random signs, magnitudes 50-100 %)")
    yaw_deg, pitch_deg, dist_frac, fovy_deg = 4.0, 2.0, 0.04, 2.0

    def after_reset(self, task: Any, rng: np.random.Generator) -> None:
        m, snap = task.model, pristine(task)
        self.applied = {}
        for cam in task.cameras:
            u = _signed(rng, 4) * self.level
            cid = m.camera(cam).id
            pos0, fovy0 = snap.model["cam_pos"][cid], float(snap.model["cam_fovy"][cid])
            R = quat_to_mat(snap.model["cam_quat"][cid])
            turn = axis_angle([0, 0, 1], np.deg2rad(self.yaw_deg * u[0])) @ axis_angle(
                R[:, 0], np.deg2rad(self.pitch_deg * u[1]))
            if int(m.cam_bodyid[cid]) == 0:
                view = -R[:, 2]  # MuJoCo cameras look along -z
                depth = -pos0[2] / view[2] if view[2] < -1e-6 else 1.0
                pivot = pos0 + depth * view
                m.cam_pos[cid] = pivot + (1 + self.dist_frac * u[2]) * (turn @ (pos0 - pivot))
            m.cam_quat[cid] = mat_to_quat(turn @ R)
            m.cam_fovy[cid] = np.clip(fovy0 + self.fovy_deg * u[3], 10.0, 120.0)
            self.applied[cam] = {"yaw_deg": self.yaw_deg * u[0], "pitch_deg": self.pitch_deg * u[1],
                                 "distance_scale": 1 + self.dist_frac * u[2],
                                 "fovy_deg": float(m.cam_fovy[cid]),
                                 "moved_m": float(np.linalg.norm(m.cam_pos[cid] - pos0))}


class Lighting(Perturbation):
    """Scales light intensity, tints its colour and turns the light directions."""

    name = "light"
    fields = "model.light_diffuse/specular/dir, model.vis.headlight"
    levels_doc = ("intensity x exp(+-0.25 level) (within 0.25-3), colour tint of 10 % x level, "
                  "light directions turned by up to 6 deg x level")

    def after_reset(self, task: Any, rng: np.random.Generator) -> None:
        m, snap = task.model, pristine(task)
        sign, mag = float(rng.choice([-1.0, 1.0])), float(rng.uniform(0.5, 1.0))
        gain = float(np.clip(np.exp(sign * mag * 0.25 * self.level), 0.25, 3.0))
        tint = rng.normal(size=3)
        tint = (tint - tint.mean()) / (np.linalg.norm(tint - tint.mean()) + 1e-12)
        colour = np.clip(1.0 + 0.1 * self.level * tint, 0.0, None)
        axes = rng.normal(size=(m.nlight, 3))
        angles = np.deg2rad(6.0 * self.level * rng.uniform(0.5, 1.0, size=m.nlight))
        for i in range(m.nlight):
            d0 = snap.model["light_dir"][i]
            axis = np.cross(d0, axes[i]) if np.linalg.norm(np.cross(d0, axes[i])) > 1e-6 else axes[i]
            d = axis_angle(axis, angles[i]) @ d0
            m.light_dir[i] = d / (np.linalg.norm(d) + 1e-12)
        m.light_diffuse[:] = snap.model["light_diffuse"] * gain * colour
        m.light_specular[:] = snap.model["light_specular"] * gain
        m.light_ambient[:] = snap.model["light_ambient"] * gain * colour
        m.vis.headlight.ambient = snap.headlight["ambient"] * gain * colour
        m.vis.headlight.diffuse = snap.headlight["diffuse"] * gain * colour
        m.vis.headlight.specular = snap.headlight["specular"] * gain
        self.applied = {"gain": gain, "colour": colour, "turn_deg": np.rad2deg(angles)}


def background_parts(model: Any, names: tuple[str, ...] = BACKGROUND_BODIES
                     ) -> tuple[list[int], list[int], list[int]]:
    """Geoms, untextured materials and textures of the floor, table, walls and sky (bodies ``names``)."""
    import mujoco

    bodies = {i for i in range(model.nbody) if model.body(i).name in names} | {0}
    geoms = [g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in bodies]
    mats = sorted({int(model.geom_matid[g]) for g in geoms if model.geom_matid[g] >= 0})
    # MuJoCo draws a geom with a material in the material's colour unless the geom's own
    # rgba was changed from the default, so only material-less geoms are recoloured directly.
    geoms = [g for g in geoms if model.geom_matid[g] < 0]
    textures = {int(t) for mat in mats for t in model.mat_texid[mat] if t >= 0}
    textures |= {t for t in range(model.ntex) if model.tex_type[t] == int(mujoco.mjtTexture.mjTEXTURE_SKYBOX)}
    plain = [mat for mat in mats if not np.any(model.mat_texid[mat] >= 0)]
    return geoms, plain, sorted(textures)


def _pattern(h: int, w: int, kind: int, period: float, angle: float, rng: np.random.Generator) -> np.ndarray:
    """A procedural texture in [0, 1]: checkerboard, stripes or smooth noise.

    Drawn on a grid of at most 256 px a side and resized (textures are up to 1024 px).
    """
    import cv2

    f = max(1.0, max(h, w) / 256.0)
    sh, sw, p = max(2, int(round(h / f))), max(2, int(round(w / f))), period / f
    y, x = np.mgrid[0:sh, 0:sw].astype(np.float32)
    if kind == 0:
        small = ((np.floor(x / p) + np.floor(y / p)) % 2).astype(np.float32)
    elif kind == 1:
        u = x * np.cos(angle) + y * np.sin(angle)
        small = (0.5 + 0.5 * np.sin(2 * np.pi * u / (2 * p))).astype(np.float32)
    else:
        coarse = rng.uniform(0, 1, size=(max(2, int(sh / p)), max(2, int(sw / p)))).astype(np.float32)
        small = cv2.resize(coarse, (sw, sh), interpolation=cv2.INTER_CUBIC).clip(0, 1)
    if (sh, sw) == (h, w):
        return small
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


class Background(Perturbation):
    """Recolours the floor, table and walls and blends a new texture into them."""

    name = "background"
    fields = "model.tex_data (table/floor/wall/sky textures), model.geom_rgba, model.mat_rgba"
    levels_doc = ("blend 18 % x level of a random colour with a random checker / stripe / noise "
                  "pattern into every background texture and colour")
    bodies: tuple[str, ...] = BACKGROUND_BODIES  # the scene's floor, table and wall bodies

    def after_reset(self, task: Any, rng: np.random.Generator) -> None:
        m, snap = task.model, pristine(task)
        geoms, plain, textures = background_parts(m, self.bodies)
        alpha = 0.18 * self.level
        colour = rng.uniform(0.0, 1.0, size=3)
        kind, period = int(rng.integers(0, 3)), float(rng.uniform(8.0, 48.0))
        angle = float(rng.uniform(0, np.pi))
        pattern_seed = int(rng.integers(0, 2**31 - 1))
        for g in geoms:
            rgba = snap.model["geom_rgba"][g]
            m.geom_rgba[g, :3] = (1 - alpha) * rgba[:3] + alpha * colour
        for mat in plain:
            rgba = snap.model["mat_rgba"][mat]
            m.mat_rgba[mat, :3] = (1 - alpha) * rgba[:3] + alpha * colour
        for tid in textures:
            start, n = texture_slice(m, tid)
            h, w, c = int(m.tex_height[tid]), int(m.tex_width[tid]), int(m.tex_nchannel[tid])
            orig = snap.model["tex_data"][start:start + n].reshape(h, w, c).astype(np.float32)
            pat = _pattern(h, w, kind, period, angle, np.random.default_rng([pattern_seed, tid]))
            target = 255.0 * colour[None, None, :c] * (0.55 + 0.45 * pat[..., None])
            new = (1 - alpha) * orig + alpha * target.astype(np.float32)
            m.tex_data[start:start + n] = np.clip(new + 0.5, 0, 255).astype(np.uint8).reshape(-1)
            snap.dirty_textures.add(tid)
        upload_textures(task, textures)
        self.applied = {"alpha": alpha, "colour": colour, "pattern": ["checker", "stripes", "noise"][kind],
                        "textures": [m.texture(t).name or f"tex{t}" for t in textures]}
