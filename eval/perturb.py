"""Runtime perturbations of Meta-World episodes along the seven LIBERO-Plus dimensions.

A :class:`Perturbation` has a graded ``level`` (1 = mild ... 5 = severe) and a
``seed``. Its random draws come from a generator keyed by (seed, name, episode
seed) but *not* by the level, so at a fixed seed a higher level scales the very
same change: severity grows monotonically with the level and every episode is
reproducible. Levels are validated; names are registered in
``wam4d.registry.PERTURBATIONS``.

:class:`PerturbedTask` wraps a :class:`~wam4d.envs.metaworld.MetaWorldTask`. On every
``reset`` it first restores the pristine model (so perturbations never leak
between episodes or conditions), then runs the ``before_reset`` hooks (robot
start, layout), resets the task, runs the ``after_reset`` hooks (camera, light,
background) and re-computes derived quantities. Language perturbations rewrite
``instruction``; sensor noise acts on every rendered image, drawn from a
generator keyed by the episode and the step (so how often the camera renders,
e.g. on every step for a video or only at decisions, never changes what any
one frame looks like). Observations are otherwise made by the task's own
rendering code, exactly as in collection.

This module holds the base classes, the wrapper and the non-visual dimensions;
:mod:`wam4d.eval.perturb_visual` holds camera, light and background, and
:mod:`wam4d.eval.perturb_libero` LIBERO's seven (registered as ``libero/<name>``).
"""

from __future__ import annotations

import weakref
import zlib
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from wam4d.config import PERTURBATION_NAMES
from wam4d.errors import Wam4dError

LEVELS = (1, 2, 3, 4, 5)

# The paper's table order of the seven dimensions.
DIMENSIONS = PERTURBATION_NAMES


class Perturbation:
    """Base class: graded, seeded, re-applied on every reset."""

    name: ClassVar[str] = ""
    fields: ClassVar[str] = ""  # what it changes (for listings and reports)
    # Where it comes from, for table labels: "" (this project's, Meta-World), "native"
    # (a LIBERO-Plus variant) or "approximation" (this project's stand-in for a LIBERO-Plus one).
    origin: ClassVar[str] = ""
    levels_doc: ClassVar[str] = ""

    def __init__(self, level: int, seed: int = 0):
        if isinstance(level, bool) or not isinstance(level, int) or level not in LEVELS:
            raise Wam4dError(f"perturbation {self.name!r}: level {level!r} is not one of "
                             f"{', '.join(map(str, LEVELS))}")
        self.level = level
        self.seed = int(seed)
        self.applied: dict[str, Any] = {}

    @property
    def scale(self) -> float:
        """Level as a fraction of the most severe level (0.2 ... 1.0)."""
        return self.level / LEVELS[-1]

    def rng(self, episode_seed: int, stream: int = 0) -> np.random.Generator:
        key = [self.seed, zlib.crc32(self.name.encode()), int(episode_seed), stream]
        return np.random.default_rng(key)

    # Hooks; each receives the episode's generator.
    def env_seed(self, seed: int, rng: np.random.Generator) -> int:
        return seed

    def before_reset(self, task: Any, rng: np.random.Generator) -> None:
        return None

    def after_reset(self, task: Any, rng: np.random.Generator) -> None:
        return None

    def instruction(self, text: str, rng: np.random.Generator) -> str:
        return text

    def image(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return image

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "level": self.level, "seed": self.seed, **_plain(self.applied)}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(level={self.level}, seed={self.seed})"


def _plain(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return np.round(obj.astype(float), 5).tolist()
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


# -- pristine model state ------------------------------------------------------

_MODEL_FIELDS = ("cam_pos", "cam_quat", "cam_fovy", "light_pos", "light_dir", "light_diffuse",
                 "light_ambient", "light_specular", "geom_rgba", "mat_rgba", "tex_data")
_HEADLIGHT = ("ambient", "diffuse", "specular")


@dataclass
class Pristine:
    """Copies of every field a perturbation may touch, taken before any change."""

    model: dict[str, np.ndarray]
    headlight: dict[str, np.ndarray]
    hand_init_pos: np.ndarray
    reset_low: np.ndarray
    reset_high: np.ndarray
    dirty_textures: set[int] = field(default_factory=set)


_PRISTINE: weakref.WeakKeyDictionary[Any, Pristine] = weakref.WeakKeyDictionary()


def pristine(task: Any, fresh: bool = False) -> Pristine:
    """The pristine snapshot of ``task`` (taken on first use, before any perturbation).

    ``fresh`` takes it again: a LIBERO reset rebuilds the model, which is then pristine.
    Tasks without Meta-World's hand start and sampling box record empty ones.
    """
    snap = None if fresh else _PRISTINE.get(task)
    if snap is None:
        m, env = task.model, task.env
        space = getattr(env, "_random_reset_space", None)
        snap = Pristine(
            model={k: getattr(m, k).copy() for k in _MODEL_FIELDS},
            headlight={k: np.array(getattr(m.vis.headlight, k), dtype=np.float32) for k in _HEADLIGHT},
            hand_init_pos=np.array(getattr(env, "hand_init_pos", ()), dtype=np.float64).copy(),
            reset_low=np.array(space.low if space is not None else (), dtype=np.float64).copy(),
            reset_high=np.array(space.high if space is not None else (), dtype=np.float64).copy())
        _PRISTINE[task] = snap
    return snap


def set_reset_space(task: Any, low: np.ndarray, high: np.ndarray) -> None:
    """Replace the task's object/goal sampling box (used by the next reset)."""
    from gymnasium.spaces import Box

    task.env._random_reset_space = Box(np.asarray(low, np.float64), np.asarray(high, np.float64),
                                       dtype=np.float64)


def upload_textures(task: Any, tex_ids: set[int] | list[int]) -> None:
    """Push edited ``tex_data`` to the GPU (a renderer created later uploads it anyway)."""
    renderer = getattr(task, "_renderer", None)
    if renderer is None or not tex_ids:
        return
    import mujoco

    if renderer._gl_context is not None:
        renderer._gl_context.make_current()
    for tid in sorted(tex_ids):
        mujoco.mjr_uploadTexture(task.model, renderer._mjr_context, int(tid))


def restore(task: Any) -> None:
    """Undo every perturbation: model fields, headlight, hand start and sampling box."""
    snap = pristine(task)
    m = task.model
    for k, v in snap.model.items():
        if k == "tex_data":
            continue
        getattr(m, k)[...] = v
    for k, v in snap.headlight.items():
        setattr(m.vis.headlight, k, v)
    if snap.dirty_textures:
        for tid in snap.dirty_textures:
            a, n = texture_slice(m, tid)
            m.tex_data[a:a + n] = snap.model["tex_data"][a:a + n]
        upload_textures(task, snap.dirty_textures)
        snap.dirty_textures.clear()
    task.env.hand_init_pos = snap.hand_init_pos.copy()
    set_reset_space(task, snap.reset_low, snap.reset_high)


def texture_slice(model: Any, tid: int) -> tuple[int, int]:
    """(offset, length) of texture ``tid`` in ``model.tex_data``."""
    n = int(model.tex_width[tid]) * int(model.tex_height[tid]) * int(model.tex_nchannel[tid])
    return int(model.tex_adr[tid]), n


# -- the wrapper -----------------------------------------------------------------

# How image perturbations are drawn is part of every rollout result's identity: a change to the
# draws below bumps wam4d.fingerprint.IMAGE_DRAWS.


class PerturbedTask:
    """A MetaWorldTask with perturbations applied at every reset and render."""

    def __init__(self, task: Any, perturbations: list[Perturbation] | tuple[Perturbation, ...] = ()):
        names = [p.name for p in perturbations]
        if len(set(names)) != len(names):
            raise Wam4dError(f"perturbation listed twice in {names}")
        self.task = task
        self.perturbations = list(perturbations)
        pristine(task)
        self._instruction = task.instruction
        self.episode_seed: int | None = None
        self.steps = 0  # steps since the last reset: keys the image draws

    def reset(self, seed: int) -> np.ndarray:
        restore(self.task)
        rngs = [p.rng(seed) for p in self.perturbations]
        env_seed = int(seed)
        for p, rng in zip(self.perturbations, rngs, strict=True):
            env_seed = p.env_seed(env_seed, rng)
            p.before_reset(self.task, rng)
        self.task.reset(env_seed)
        self._finish_reset(rngs, seed, self.task.env.data)
        return self.task.obs

    def _finish_reset(self, rngs: list[np.random.Generator], seed: int, data: Any) -> None:
        """After the simulator's reset: the perturbations' edits, the perturbed instruction and
        the episode's counters (shared by every benchmark's wrapper)."""
        import mujoco

        for p, rng in zip(self.perturbations, rngs, strict=True):
            p.after_reset(self.task, rng)
        mujoco.mj_forward(self.task.model, data)
        text = self.task.instruction
        for p, rng in zip(self.perturbations, rngs, strict=True):
            text = p.instruction(text, rng)
        self._instruction = text
        self.episode_seed = int(seed)
        self.steps = 0

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, dict[str, Any]]:
        self.steps += 1
        return self.task.step(action)

    def render(self, camera: str) -> np.ndarray:
        """The task's image with the image perturbations of this step (stream 1 + step)."""
        image = self.task.render(camera)
        if self.episode_seed is None:
            return image
        for p in self.perturbations:
            image = p.image(image, p.rng(self.episode_seed, stream=1 + self.steps))
        return image

    @property
    def instruction(self) -> str:
        return self._instruction

    def describe(self) -> list[dict[str, Any]]:
        return [p.describe() for p in self.perturbations]

    def __getattr__(self, name: str) -> Any:  # step, obs, expert, camera_geometry, fps, ...
        return getattr(self.task, name)


# -- robot initial state ---------------------------------------------------------

class RobotInit(Perturbation):
    """Moves the hand's start position (Meta-World's ``hand_init_pos``)."""

    name = "robot"
    fields = "env.hand_init_pos (hand start, metres)"
    levels_doc = "hand start offset of 0.03 x level m in a random direction (z offset halved)"
    step_m = 0.03

    def before_reset(self, task: Any, rng: np.random.Generator) -> None:
        env = task.env
        direction = rng.normal(size=3)
        direction[2] *= 0.5
        direction /= np.linalg.norm(direction) + 1e-12
        base = pristine(task).hand_init_pos
        target = base + direction * self.step_m * self.level
        target = np.clip(target, np.asarray(env.mocap_low) + 0.02, np.asarray(env.mocap_high) - 0.02)
        env.hand_init_pos = target
        self.applied = {"hand_init_pos": target, "offset_m": float(np.linalg.norm(target - base))}


# -- layout ---------------------------------------------------------------------

class Layout(Perturbation):
    """Object and goal placement drawn from a widened box around the training one."""

    name = "layout"
    fields = "env._random_reset_space (object/goal sampling box)"
    levels_doc = ("each varying coordinate's half-range x (1 + 0.3 level) + 0.01 level m, clipped "
                  "to the hand workspace and never below the table; placement re-seeded")

    def env_seed(self, seed: int, rng: np.random.Generator) -> int:
        return int(rng.integers(0, 2**31 - 1))

    def widened(self, task: Any) -> tuple[np.ndarray, np.ndarray]:
        snap = pristine(task)
        low, high = snap.reset_low, snap.reset_high
        centre, half = 0.5 * (low + high), 0.5 * (high - low)
        varying = half > 1e-9
        new_half = np.where(varying, half * (1 + 0.3 * self.level) + 0.01 * self.level, 0.0)
        new_low, new_high = centre - new_half, centre + new_half
        if low.size % 3 == 0:  # (x, y, z) triplets: keep inside the workspace, above the table
            env = task.env
            lo_ws = np.tile(np.asarray(env.mocap_low, np.float64), low.size // 3)
            hi_ws = np.tile(np.asarray(env.mocap_high, np.float64), low.size // 3)
            lo_ws[2::3] = low[2::3]
            new_low = np.where(varying, np.maximum(new_low, np.minimum(lo_ws, low)), low)
            new_high = np.where(varying, np.minimum(new_high, np.maximum(hi_ws, high)), high)
        return new_low, new_high

    def before_reset(self, task: Any, rng: np.random.Generator) -> None:
        low, high = self.widened(task)
        set_reset_space(task, low, high)
        self.applied = {"reset_low": low, "reset_high": high}

    def after_reset(self, task: Any, rng: np.random.Generator) -> None:
        snap = pristine(task)
        vec = np.asarray(task.env._last_rand_vec, np.float64)
        outside = bool(np.any((vec < snap.reset_low - 1e-9) | (vec > snap.reset_high + 1e-9)))
        self.applied["rand_vec"] = vec
        self.applied["outside_training_box"] = outside


# -- sensor noise ---------------------------------------------------------------

class SensorNoise(Perturbation):
    """Gaussian pixel noise on every rendered image, plus a slight blur from level 3."""

    name = "noise"
    fields = "rendered image (uint8 pixels)"
    levels_doc = "i.i.d. Gaussian noise, sigma = 5 x level (of 255); Gaussian blur sigma 0.3 x (level-2) from level 3"

    def image(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        img = image.astype(np.float32)
        if self.level >= 3:
            import cv2

            img = cv2.GaussianBlur(img, (0, 0), 0.3 * (self.level - 2))
        img += rng.normal(0.0, 5.0 * self.level, size=img.shape).astype(np.float32)
        self.applied = {"sigma": 5.0 * self.level, "blur_sigma": max(0.0, 0.3 * (self.level - 2))}
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def registry_name(name: str, benchmark: str = "metaworld") -> str:
    """The registry entry of dimension ``name`` in ``benchmark`` (LIBERO's are ``libero/<name>``)."""
    return name if benchmark == "metaworld" or "/" in name else f"{benchmark}/{name}"


def build(name: str, level: int, seed: int = 0, benchmark: str = "metaworld") -> Perturbation:
    """The perturbation ``name`` of ``benchmark`` at ``level`` (unknown names list the valid ones)."""
    from wam4d.eval import PERTURBATIONS

    return PERTURBATIONS.get(registry_name(name, benchmark))(level, seed)


def build_all(names: list[str] | tuple[str, ...], level: int, seed: int = 0,
              benchmark: str = "metaworld") -> list[Perturbation]:
    return [build(n, level, seed, benchmark) for n in names]
