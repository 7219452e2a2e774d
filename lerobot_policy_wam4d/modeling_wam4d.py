"""``Wam4dPolicy``: a trained wam4d policy behind LeRobot's ``PreTrainedPolicy`` contract.

``lerobot-eval`` calls :meth:`Wam4dPolicy.reset` at the start of every rollout and
:meth:`~Wam4dPolicy.select_action` every step; the policy predicts a chunk when its queue is
empty and hands out ``n_action_steps`` of it one by one. A prediction is wam4d's own
:meth:`~wam4d.models.policy.Policy.act_batch` (the same weights, normalisation and instruction
embedding); this module only turns LeRobot's batch (float [B, 3, H, W] in [0, 1], the state,
``task``) into wam4d's observation by the conventions the config records. The flow noise of
row b is :meth:`Policy.act`'s for a seed drawn from torch's global generator, so
``lerobot-eval --seed`` makes a rollout reproducible, and a seed drawn so gives the same chunk
as wam4d's ``act(..., seed=seed)``.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor

from lerobot_policy_wam4d.configuration_wam4d import IMAGE_TRANSFORMS, Wam4dConfig
from wam4d.models.inputs import resize_frames
from wam4d.models.policy import Policy

SEED_RANGE = 2**31 - 1


def checkpoint_state(record: dict[str, Any]) -> dict[str, Any]:
    """The checkpoint contents :class:`Policy` reads, without weights (loaded into its model)."""
    return {"meta": record["meta"], "step": int(record["step"]), "ema": None, "model": None,
            "config": {"frame_stride": int(record["frame_stride"])}}


def wam4d_images(pixels: Tensor, transform: str, hw: tuple[int, int]) -> np.ndarray:
    """LeRobot's frames (float [B, 3, H, W] in [0, 1]) as wam4d's: uint8 [B, h, w, 3], turned
    by ``transform`` (:data:`IMAGE_TRANSFORMS`) and resized to ``hw``."""
    pixels = pixels.detach().to("cpu", torch.float32)
    images = (pixels.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
    flips = IMAGE_TRANSFORMS[transform]
    if flips:
        images = np.flip(images, tuple(1 + a for a in flips))
    return resize_frames(np.ascontiguousarray(images), hw)


class Wam4dPolicy(PreTrainedPolicy):
    """wam4d's :class:`Policy` as a LeRobot policy (inference only)."""

    config_class = Wam4dConfig
    name = "wam4d"

    def __init__(self, config: Wam4dConfig, **kwargs: Any) -> None:
        super().__init__(config)
        record = config.checkpoint
        self.wam = Policy(checkpoint_state(record), Path(str(config.pretrained_path or "")),
                          str(config.device or "cpu"), sha256=str(record["source"]["sha256"]))
        self.model = self.wam.model  # the module LeRobot loads the weights into and moves
        if record.get("mean_frame_shape"):  # saved beside the weights, for wam4d's own loader
            self.register_buffer("mean_frame", torch.zeros(record["mean_frame_shape"]))
        self._queue: deque[Tensor] = deque()
        self._previous: Tensor | None = None

    # ------------------------------------------------------------ LeRobot's contract
    def get_optim_params(self) -> Any:
        return self.parameters()

    def reset(self) -> None:
        """A new episode: the action queue and the remembered state are emptied."""
        self._queue.clear()
        self._previous = None

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict | None]:
        raise NotImplementedError("a wam4d policy is trained with `wam4d train`, not lerobot-train")

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """Action chunks [B, chunk, A], unnormalised, on the batch's device."""
        images, states, tasks = self.observation(batch)
        seeds = torch.randint(0, SEED_RANGE, (len(images),)).tolist()
        self.wam.device = next(self.model.parameters()).device
        chunks = self.wam.act_batch(images, states, tasks, flow_steps=self.config.flow_steps,
                                    seed=[int(s) for s in seeds])
        return torch.from_numpy(chunks).to(batch[self.config.state_key].device)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """The next action [B, A]: from the queue, refilled with a new chunk when empty."""
        if not self._queue:
            chunk = self.predict_action_chunk(batch)
            steps = self.config.n_action_steps or chunk.shape[1]
            self._queue.extend(chunk[:, :steps].transpose(0, 1))
        self._previous = self._current_state(batch)
        return self._queue.popleft()

    # ------------------------------------------------------------ LeRobot batch -> wam4d
    def _current_state(self, batch: dict[str, Tensor]) -> Tensor:
        state = batch[self.config.state_key].detach().to("cpu", torch.float32)
        return state[:, self.config.state_index] if self.config.state_index else state

    def observation(self, batch: dict[str, Tensor]) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """wam4d's inputs: uint8 [B, H, W, 3] at the training dataset's resolution in wam4d's
        orientation, the state [B, D] in its layout, the instructions."""
        images = wam4d_images(batch[self.config.image_key], self.config.image_transform,
                              self.wam.dataset_hw)
        state = self._current_state(batch)
        if self.config.state_previous:
            previous = state if self._previous is None else self._previous
            state = torch.cat([state, previous], dim=1)
        tasks = batch.get("task")
        if tasks is None:
            raise ValueError("the batch has no 'task': a wam4d policy needs the instruction")
        tasks = [tasks] if isinstance(tasks, str) else [str(t) for t in tasks]
        return images, state.numpy(), tasks
