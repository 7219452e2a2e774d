"""Meta-World v3 tasks: seeded environments, upright rendering, camera geometry.

One :class:`MetaWorldTask` wraps a Meta-World env with what both demo
collection and closed-loop evaluation need, so that a policy at test time sees
images made by exactly the code that made its training data:

- per-episode seeding of the task's random vector (object and goal placement
  change with the seed; the same seed gives the same scene);
- fast offscreen rendering with ``mujoco.Renderer`` (shadows and multisampling
  off), turned upright by a 180-degree rotation about the optical axis.
  Meta-World's corner cameras are mounted upside-down; rotating (rather than
  flipping one axis) keeps the image a real pinhole camera, so the stored
  intrinsics and extrinsics stay exact;
- depth (metric z-depth), segmentation mapped to body ids, intrinsics and
  camera-to-world extrinsics in the OpenCV convention (x right, y down,
  z forward), all consistent with the upright image;
- proprioception (hand position and gripper opening, now and one step ago)
  kept apart from the privileged 39-d observation (objects and goal).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from wam4d.envs.rendering import (
    CameraGeometry,
    close_renderer,
    pinhole,
    render_body_ids,
    render_depth,
)
from wam4d.errors import Wam4dError

# OpenCV camera axes expressed in MuJoCo's camera frame (x right, y up, z back),
# composed with the 180-degree image rotation that makes Meta-World views upright.
_MJ_TO_CV_UPRIGHT = np.diag([-1.0, 1.0, -1.0])

INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "dunk the basketball into the basket",
    "bin-picking-v3": "grasp the puck from one bin and place it into the other bin",
    "box-close-v3": "grasp the cover and close the box with it",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "bypass the wall and press the button from the top",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "bypass the wall and press the button",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "rotate the dial 180 degrees",
    "disassemble-v3": "pick the nut off the peg",
    "door-close-v3": "close the door with a revolving joint",
    "door-lock-v3": "lock the door by rotating the lock clockwise",
    "door-open-v3": "open the door with a revolving joint",
    "door-unlock-v3": "unlock the door by rotating the lock counter-clockwise",
    "hand-insert-v3": "insert the gripper into the hole",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "open the drawer",
    "faucet-open-v3": "rotate the faucet counter-clockwise",
    "faucet-close-v3": "rotate the faucet clockwise",
    "hammer-v3": "hammer the screw on the wall",
    "handle-press-side-v3": "press the handle down sideways",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up sideways",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "peg-insert-side-v3": "insert the peg sideways into the hole",
    "pick-place-wall-v3": "pick the puck, bypass the wall and place it at the goal",
    "pick-out-of-hole-v3": "pick the peg out of the hole",
    "reach-v3": "reach the goal position",
    "push-back-v3": "push the puck backwards to the goal",
    "push-v3": "push the puck to the goal",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "plate-slide-v3": "slide the plate into the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the cabinet",
    "plate-slide-back-v3": "slide the plate out of the cabinet",
    "plate-slide-back-side-v3": "slide the plate sideways out of the cabinet",
    "peg-unplug-side-v3": "unplug the peg sideways",
    "soccer-v3": "kick the soccer ball into the goal",
    "stick-push-v3": "grasp the stick and push the box with it",
    "stick-pull-v3": "grasp the stick and pull the box with it",
    "push-wall-v3": "bypass the wall and push the puck to the goal",
    "reach-wall-v3": "bypass the wall and reach the goal",
    "shelf-place-v3": "pick up the puck and place it onto the shelf",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-open-v3": "push the window open",
    "window-close-v3": "push the window closed",
}


@functools.cache
def task_names() -> tuple[str, ...]:
    """All Meta-World v3 task names (imports metaworld)."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return tuple(sorted(ALL_V3_ENVIRONMENTS))


def check_tasks(names: tuple[str, ...] | list[str]) -> None:
    """Fail with the list of valid names if any task is unknown."""
    valid = task_names()
    bad = [n for n in names if n not in valid]
    if bad:
        raise Wam4dError(f"unknown Meta-World task(s) {', '.join(bad)}; available: {', '.join(valid)}")


def instruction(task: str) -> str:
    return INSTRUCTIONS.get(task, task.removesuffix("-v3").replace("-", " "))


def proprio(obs: np.ndarray) -> np.ndarray:
    """What the robot knows about itself: hand xyz and gripper, now and one step ago."""
    return np.concatenate([obs[0:4], obs[18:22]]).astype(np.float32)


PROPRIO_NAMES = ["hand_x", "hand_y", "hand_z", "gripper", "prev_hand_x", "prev_hand_y",
                 "prev_hand_z", "prev_gripper"]


class MetaWorldTask:
    """A seeded Meta-World env with upright RGB / depth / segmentation rendering."""

    def __init__(self, task: str, image_size: int = 128, cameras: tuple[str, ...] = ("corner3",)):
        check_tasks([task])
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        self.task = task
        self.image_size = image_size
        self.env = ALL_V3_ENVIRONMENTS[task]()
        # What Meta-World's set_task() does, with our own seeded placement instead
        # of a frozen random vector: full observation (goal visible to the expert).
        self.env._set_task_called = True
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        if self.env._partially_observable:
            self.env.__dict__.pop("sawyer_observation_space", None)
            self.env._partially_observable = False
        self.model = self.env.model
        names = [self.model.camera(i).name for i in range(self.model.ncam)]
        bad = [c for c in cameras if c not in names]
        if bad:
            raise Wam4dError(f"unknown camera(s) {', '.join(bad)} for {task}; available: {', '.join(names)}")
        self.cameras = tuple(cameras)
        self.model.light_castshadow[:] = 0
        self.model.vis.quality.offsamples = 0
        self._renderer: Any = None
        self._obs: np.ndarray | None = None
        self.max_steps = int(self.env.max_path_length)

    # -- episode control -------------------------------------------------
    @property
    def fps(self) -> int:
        return int(round(1.0 / self.env.dt))

    @property
    def instruction(self) -> str:
        return instruction(self.task)

    def reset(self, seed: int) -> np.ndarray:
        """Start the episode of ``seed``: object/goal placement drawn from it."""
        self.env.seed(int(seed))
        self.env._last_rand_vec = None
        obs, _ = self.env.reset()
        self._obs = obs
        return obs

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, dict[str, Any]]:
        obs, reward, _, truncated, info = self.env.step(np.asarray(action, dtype=np.float64))
        self._obs = obs
        info = dict(info)
        info["truncated"] = bool(truncated)
        return obs, float(reward), info

    @property
    def obs(self) -> np.ndarray:
        if self._obs is None:
            raise RuntimeError("call reset() first")
        return self._obs

    def expert(self) -> Any:
        """Meta-World's bundled scripted policy for this task."""
        from metaworld.policies import ENV_POLICY_MAP

        return ENV_POLICY_MAP[self.task]()

    # -- rendering --------------------------------------------------------
    @property
    def renderer(self) -> Any:
        if self._renderer is None:
            import mujoco

            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
        return self._renderer

    def _update_scene(self, camera: str) -> Any:
        import mujoco

        r = self.renderer
        r.update_scene(self.env.data, camera=camera)
        # Planar reflections double the CPU render time and are not visible
        # from Meta-World's cameras; the skybox is never in view either.
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        return r

    def render(self, camera: str) -> np.ndarray:
        """Upright RGB image [H, W, 3] uint8."""
        return np.ascontiguousarray(self._update_scene(camera).render()[::-1, ::-1])

    def render_depth(self, camera: str) -> np.ndarray:
        """Upright metric z-depth [H, W] float32 (metres along the optical axis)."""
        depth = render_depth(self.renderer, lambda: self._update_scene(camera))
        return np.ascontiguousarray(depth[::-1, ::-1])

    def render_segmentation(self, camera: str) -> np.ndarray:
        """Upright body id per pixel [H, W] int32; -1 where no geom is seen."""
        body = render_body_ids(self.renderer, lambda: self._update_scene(camera), self.model.geom_bodyid)
        return np.ascontiguousarray(body[::-1, ::-1])

    def camera_geometry(self, camera: str) -> CameraGeometry:
        """Intrinsics and camera-to-world pose of the upright image of ``camera``."""
        return pinhole(self.model, self.env.data, camera, self.image_size, _MJ_TO_CV_UPRIGHT)

    def body_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World positions [B, 3] and quaternions (w, x, y, z) [B, 4] of all bodies."""
        data = self.env.data
        return data.xpos.copy(), data.xquat.copy()

    def body_names(self) -> list[str]:
        return [self.model.body(i).name for i in range(self.model.nbody)]

    def close(self) -> None:
        close_renderer(self._renderer)
        self._renderer = None
        self.env.close()
