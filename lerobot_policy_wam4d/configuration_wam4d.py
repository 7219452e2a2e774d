"""The ``wam4d`` policy config: the LeRobot fields, the conventions that turn a LeRobot batch into
wam4d's observation, and the checkpoint's own record (``checkpoint``: architecture, statistics,
instruction embedding, image sizes, frame stride; what :class:`wam4d.models.policy.Policy` reads).

Every convention is read from here, never from the benchmark's name: ``wam4d export`` writes them
(:mod:`lerobot_policy_wam4d.export`), and any of them can be set on ``lerobot-eval``'s command line
(``--policy.image_transform=...``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs.policies import PreTrainedConfig
from lerobot.optim.optimizers import AdamWConfig

# How a LeRobot frame becomes wam4d's upright image: the flips to apply ([H, W] axes).
IMAGE_TRANSFORMS = {"none": (), "hflip": (1,), "vflip": (0,), "rot180": (0, 1)}


@PreTrainedConfig.register_subclass("wam4d")
@dataclass
class Wam4dConfig(PreTrainedConfig):
    """A trained wam4d policy, evaluated through LeRobot (inference only)."""

    n_obs_steps: int = 1
    # actions of a chunk executed before the next prediction; 0: the whole chunk
    n_action_steps: int = 0
    flow_steps: int = 10
    # the LeRobot batch keys of wam4d's camera and state
    image_key: str = "observation.image"
    state_key: str = "observation.state"
    image_transform: str = "none"  # one of IMAGE_TRANSFORMS
    # values of LeRobot's state, in wam4d's order, that make wam4d's state (empty: all of it)
    state_index: list[int] = field(default_factory=list)
    # wam4d's state ends with the same values one environment step earlier (Meta-World)
    state_previous: bool = False
    benchmark: str = ""
    # what the checkpoint recorded: meta, step, frame_stride, source (path, sha256)
    checkpoint: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.image_transform not in IMAGE_TRANSFORMS:
            raise ValueError(f"image_transform {self.image_transform!r} is not one of "
                             f"{', '.join(IMAGE_TRANSFORMS)}")
        if self.n_action_steps < 0:
            raise ValueError(f"n_action_steps must be >= 0, got {self.n_action_steps}")

    @property
    def action_chunk(self) -> int:
        return int(self.checkpoint["meta"]["model_config"]["action_chunk"])

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=1e-4)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        if self.image_key not in (self.input_features or {}):
            raise ValueError(f"input_features lack the camera {self.image_key}")

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.action_chunk))

    @property
    def reward_delta_indices(self) -> None:
        return None
