"""What every backbone shares: the generated video target and Euler sampling.

A backbone has a ``cfg`` with ``video_target`` (``residual`` | ``frame``),
``target_scale``, ``action_chunk`` and ``action_dim``, reports the shape of its
future video latents (:attr:`FlowBackbone.video_noise_shape`) and is called as
``model(cond, video_t, actions_t, state, text, t, t_action)`` returning the two
velocities; these methods are then the same for all of them.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

# Smallest flow time used to turn a predicted clean target into a velocity
# (x-prediction: v = (x_t - x) / max(t, T_MIN)); avoids dividing by ~0.
T_MIN = 0.05


class FlowBackbone:
    """Mixin of the video target and sampling (see the module docstring)."""

    @property
    def video_noise_shape(self) -> tuple[int, int, int]:
        """(future latent frames, tokens per latent frame, channels per token) of the noise."""
        raise NotImplementedError

    def future_target(self, cond: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
        """What the flow generates for future latents [B, Ff, N, P] given the current
        frame's cond [B, N, P]: the change from the current frame (``residual``) or
        the frames themselves (``frame``), divided by ``target_scale``."""
        x = future - cond[:, None] if self.cfg.video_target == "residual" else future
        return x / self.cfg.target_scale

    def future_from_target(self, cond: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`future_target`: future latents from a generated target."""
        target = target * self.cfg.target_scale
        return target + cond[:, None] if self.cfg.video_target == "residual" else target

    @staticmethod
    def velocity_from_x(video_t: torch.Tensor, x_hat: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The velocity of a head that predicts the clean target: ``x_t = (1-t) x + t eps``."""
        return (video_t - x_hat) / t.clamp_min(T_MIN).view(-1, 1, 1, 1).to(x_hat.dtype)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, state: torch.Tensor, text: torch.Tensor, *,
               steps: int = 10, generator: torch.Generator | Sequence[torch.Generator] | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Euler integration from noise (t = 1) to data (t = 0) for ``steps`` steps.

        Returns (future latents [B, Ff, N, P], normalised actions [B, chunk, A]);
        a residual target is added back to the current frame. ``generator`` may be one
        per row: row b's noise is then what a batch of one draws from ``generator[b]``,
        so a batched call starts from the same noise as its rows called one by one.
        """
        if steps < 1:
            raise ValueError(f"flow steps must be >= 1, got {steps}")
        b, cfg = cond.shape[0], self.cfg
        dev, dt = cond.device, cond.dtype
        shapes = ((*self.video_noise_shape,), (cfg.action_chunk, cfg.action_dim))
        if isinstance(generator, Sequence):
            if len(generator) != b:
                raise ValueError(f"{len(generator)} generators for a batch of {b}")
            rows = [[torch.randn((1, *s), generator=g, device=dev, dtype=dt) for s in shapes]
                    for g in generator]
            video, act = (torch.cat(parts) for parts in zip(*rows, strict=True))
        else:
            video, act = (torch.randn((b, *s), generator=generator, device=dev, dtype=dt) for s in shapes)
        times = torch.linspace(1.0, 0.0, steps + 1, device=dev)
        for i in range(steps):
            t = times[i].expand(b)
            v_vid, v_act = self(cond, video, act, state, text, t)
            h = times[i + 1] - times[i]
            video, act = video + h * v_vid, act + h * v_act
        return self.future_from_target(cond, video), act
