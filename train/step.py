"""The one training objective shared by baseline, cached and online modes.

``L = w_latent L_latent + w_action L_action + lambda_motion L_motion + lambda_dest L_dest``.
The modes differ only in where the teacher tokens ``z`` come from (none, the
cache, or the teacher run in the step); everything else — noise, forward,
capture, projection, losses — is this module, so cost comparisons are fair.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from wam4d.config import TrainConfig
from wam4d.models.blocks import BlockCapture
from wam4d.models.flow import T_MIN
from wam4d.models.inputs import normalise_frames
from wam4d.train.align import Aligner, group_frames, latent_frame_groups, pool_grid

_DEFAULTS = TrainConfig()


@dataclass(frozen=True)
class Weights:
    """The loss weights of one step; the defaults are the config's (``train.*``)."""

    latent: float = _DEFAULTS.latent_weight
    action: float = _DEFAULTS.action_weight
    motion: float = _DEFAULTS.align.lambda_motion
    dest: float = _DEFAULTS.align.lambda_dest
    latent_space: str = _DEFAULTS.latent_loss  # on the velocity, or on the clean target (x-head only)

    @classmethod
    def from_config(cls, cfg: Any) -> Weights:
        """The loss weights a TrainConfig sets."""
        return cls(cfg.latent_weight, cfg.action_weight, cfg.align.lambda_motion,
                   cfg.align.lambda_dest, cfg.latent_loss)


@dataclass
class Noise:
    t: torch.Tensor  # [B] flow time of the video
    video: torch.Tensor  # [B, Ff, N, P]
    action: torch.Tensor  # [B, chunk, A]
    t_action: torch.Tensor | None = None  # [B] flow time of the actions (None = t)


class NoTargets:
    """The baseline's teacher tokens: none (``targets`` as :class:`~wam4d.train.online.OnlineTargets`)."""

    def targets(self, batch: dict[str, torch.Tensor]) -> tuple[None, int]:
        return None, 0


class CachedTargets:
    """The cached mode's teacher tokens: the batch's own, read from the feature cache by the
    loader (``targets`` as :class:`~wam4d.train.online.OnlineTargets`)."""

    def targets(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, int]:
        return batch["teacher"], 0


def noise_seed(seed: int, step: int, micro: int, rank: int, stream: int = 0) -> int:
    """A 63-bit seed for one micro-batch: resumable without saving a generator."""
    ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, stream, step, micro, rank])
    return int(ss.generate_state(1, np.uint64)[0]) >> 1


def shift_time(u: torch.Tensor, shift: float) -> torch.Tensor:
    """``s u / (1 + (s - 1) u)``: uniform times moved towards the noise end for ``s > 1``
    (the timestep shift of SD3), identity for ``s = 1``."""
    return u if shift == 1.0 else shift * u / (1.0 + (shift - 1.0) * u)


def draw_noise(model: nn.Module, batch_size: int, seed: int, device: torch.device,
               time_shift: float = 1.0, independent: bool = False) -> Noise:
    """Flow times and Gaussian noise for both modalities, from one seed.

    One uniform time per sample; with ``time_shift != 1`` the video's time is that
    time shifted towards the noise end, while the actions keep the uniform one (a
    policy trained mostly at high noise loses its final denoising steps: measured,
    clean success fell from 60 % to 15 %). ``independent`` draws the actions' time
    uniformly on its own (after the other draws, so the rest of the noise is unchanged).
    """
    cfg = model.cfg
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(batch_size, generator=g)
    video = torch.randn(batch_size, *model.video_noise_shape, generator=g)
    action = torch.randn(batch_size, cfg.action_chunk, cfg.action_dim, generator=g)
    t = shift_time(u, time_shift).to(device)
    if independent:
        return Noise(t, video.to(device), action.to(device),
                     torch.rand(batch_size, generator=g).to(device))
    t_action = None if time_shift == 1.0 else u.to(device)
    return Noise(t, video.to(device), action.to(device), t_action)


class Objective(nn.Module):
    """Model (+ aligner) with the block capture; ``forward`` returns every loss term."""

    def __init__(self, model: nn.Module, aligner: Aligner | None, block: str | None,
                 weights: Weights, teacher_grid: tuple[int, int] | None = None):
        super().__init__()
        self.model = model
        self.aligner = aligner
        self.weights = weights
        self.block = block
        self.teacher_grid = teacher_grid
        factor = int(getattr(model.latent, "temporal_factor", 1))
        self.groups = latent_frame_groups(model.cfg.future_frames + 1, 1) if factor == 1 else None
        self.temporal_factor = factor
        self.capture = (BlockCapture(model, block, select=model.video_tokens)
                        if aligner is not None and block else None)

    def match_teacher(self, z: torch.Tensor) -> torch.Tensor:
        """Teacher tokens of the window frames [B, F, Nt, D] -> the WAM's [B, F_lat, N, D]."""
        z = pool_grid(z, self.teacher_grid, self.model.cfg.grid)
        groups = self.groups or latent_frame_groups(z.shape[1], self.temporal_factor)
        return group_frames(z, groups)

    def forward(self, batch: dict[str, torch.Tensor], noise: Noise,
                z: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        model = self.model
        if "latents" in batch:  # encoded once by the frozen encoder (store.latents)
            patches = batch["latents"]
        else:
            patches = model.encode_frames(normalise_frames(batch["frames"]))  # frames [B, F, 3, h, w]
        cond = patches[:, 0]
        x = model.future_target(cond, patches[:, 1:])
        a = batch["actions"]
        t = noise.t
        t_act = t if noise.t_action is None else noise.t_action
        tv = t.view(-1, 1, 1, 1)
        ta = t_act.view(-1, 1, 1)
        x_t = (1 - tv) * x + tv * noise.video
        a_t = (1 - ta) * a + ta * noise.action
        v_vid, v_act = model(cond, x_t, a_t, batch["state"], batch["text"], t, noise.t_action)
        if self.weights.latent_space == "x":
            # the clean target the head predicted: x_t - max(t, T_MIN) * v (exact for an x-head)
            x_hat = x_t - t.clamp_min(T_MIN).view(-1, 1, 1, 1) * v_vid
            latent = F.mse_loss(x_hat.float(), x.float())
        else:
            latent = F.mse_loss(v_vid.float(), (noise.video - x).float())
        out = {"latent": latent,
               "action": F.mse_loss(v_act.float(), (noise.action - a).float())}
        w = self.weights
        total = w.latent * out["latent"] + w.action * out["action"]
        if self.capture is not None:
            h = self.capture.pop()
            if z is None:
                raise RuntimeError("alignment is on but no teacher tokens were given")
            align = self.aligner(h.float(), self.match_teacher(z.to(h.device)))
            out.update(align)
            total = total + w.motion * out["motion"] + w.dest * out["dest"]
        out["total"] = total
        return out


def aligned_block_params(model: nn.Module, block: str, names: list[str]) -> list[nn.Parameter]:
    """Trainable parameters of the blocks up to and including the aligned ``block`` (``names``:
    the backbone's blocks, :func:`~wam4d.models.blocks.block_names`)."""
    upto = names[: names.index(block) + 1] if block in names else [block]
    return [p for name in upto for p in model.get_submodule(name).parameters() if p.requires_grad]


def gradient_norms(losses: dict[str, torch.Tensor], weights: Weights,
                   params: list[nn.Parameter]) -> dict[str, float]:
    """Gradient norms over ``params`` of the main objective and of each alignment term.

    ``grad/align_ratio`` is ``||grad(lambda_m L_motion + lambda_d L_dest)|| /
    ||grad(w_l L_latent + w_a L_action)||``, the number to calibrate the
    lambdas by; ``grad/motion`` and ``grad/dest`` are the unweighted terms'
    norms, so that the ratio at any other lambda can be read off. Keeps the
    graph for the step's own backward pass.
    """
    def grads(loss: torch.Tensor) -> list[torch.Tensor]:
        got = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
        return [torch.zeros_like(p) if g is None else g.detach() for p, g in zip(params, got, strict=True)]

    def norm(gs: list[torch.Tensor]) -> float:
        return float(torch.sqrt(sum((g.float() ** 2).sum() for g in gs)))

    main = grads(weights.latent * losses["latent"] + weights.action * losses["action"])
    motion, dest = grads(losses["motion"]), grads(losses["dest"])
    align = [weights.motion * m + weights.dest * d for m, d in zip(motion, dest, strict=True)]
    n_main = norm(main)
    return {"grad/main": n_main, "grad/motion": norm(motion), "grad/dest": norm(dest),
            "grad/align_ratio": norm(align) / max(n_main, 1e-12)}


@torch.no_grad()
def validation_losses(obj: nn.Module, loader: Any, targets: Any, model: nn.Module, seed: int,
                      time_shift: float, device: torch.device,
                      autocast: Any) -> dict[str, float]:
    """Mean losses (``val/<term>``, over samples) of ``obj`` on ``loader``'s batches, batch ``i``
    with the fixed noise of seed ``seed`` (drawn for ``model``); teacher tokens from ``targets``
    (``targets(batch)``), the forward pass under ``autocast``."""
    obj.eval()
    sums: dict[str, float] = {}
    n = 0
    for i, batch in enumerate(loader):
        batch = to_device(batch, device)
        b = batch["frames"].shape[0]
        noise = draw_noise(model, b, noise_seed(seed, 0, i, 0, stream=1), device, time_shift)
        z, _ = targets.targets(batch)
        with autocast:
            losses = obj(batch, noise, z)
        for k, v in losses.items():
            sums[k] = sums.get(k, 0.0) + float(v) * b
        n += b
    return {f"val/{k}": v / n for k, v in sums.items()}


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}
