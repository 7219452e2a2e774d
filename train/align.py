"""4D-WAM alignment: projectors, token matching, L_motion and L_dest.

Model-agnostic: :class:`wam4d.models.blocks.BlockCapture` hooks any ``nn.Module``
block addressed by name and keeps its output *without detaching*, so the alignment
loss trains the blocks up to the captured one and no block after it. The student tokens are
projected by a trainable 2-layer GELU MLP ``P_h``, the teacher tokens by a
frozen, seeded one ``P_z`` (stored in checkpoints, its hash recorded).

Losses (paper eqs. 4-8; see ``train/README.md`` for the defaults table):

* ``L_motion``: per token l2-normalise, differences of consecutive frames,
  ``1 - cos``, mean over batch, frame pairs and tokens. The official release
  skips the pre-normalisation (``prenorm=False``).
* ``L_dest``: first frame = source, last frame = destination;
  ``KL(softmax(s_z / tau) || softmax(s_h / tau))`` per source token, averaged
  over sources. Official variants weight the sources by a softmax
  (``tau_src``) over the top ``src_topk`` fraction of tokens by teacher motion,
  may mix a destination prior into the target, and scale the result.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from wam4d.configtools import ConfigError
from wam4d.errors import Wam4dError
from wam4d.train.loss_kernels import cosine_to_fixed, unit_rows

# ------------------------------------------------------------- projectors


def make_projector(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """The 2-layer GELU MLP of eq. 2."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))


def frozen_projector(in_dim: int, hidden: int, out_dim: int, seed: int) -> nn.Sequential:
    """P_z: drawn from its own seeded generator (independent of the global RNG), frozen."""
    proj = make_projector(in_dim, hidden, out_dim)
    gen = torch.Generator().manual_seed(int(seed))
    with torch.no_grad():
        for layer in (proj[0], proj[2]):
            bound = 1.0 / math.sqrt(layer.in_features)
            layer.weight.copy_(torch.rand(layer.weight.shape, generator=gen) * 2 * bound - bound)
            layer.bias.copy_(torch.rand(layer.bias.shape, generator=gen) * 2 * bound - bound)
    proj.requires_grad_(False)
    return proj


def module_hash(module: nn.Module) -> str:
    """SHA-256 (16 hex) of a module's parameters and buffers, in state-dict order."""
    h = hashlib.sha256()
    for name, tensor in module.state_dict().items():
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


# ---------------------------------------------------------- token matching


def pool_grid(tokens: torch.Tensor, src: tuple[int, int], dst: tuple[int, int]) -> torch.Tensor:
    """Average-pool row-major tokens [..., rs*cs, D] on grid ``src`` onto grid ``dst``.

    Only whole factors are allowed (e.g. 16x16 -> 8x8); anything else fails.
    """
    (rs, cs), (rd, cd) = src, dst
    if tokens.shape[-2] != rs * cs:
        raise Wam4dError(f"teacher tokens: {tokens.shape[-2]} tokens do not fill the recorded "
                         f"grid {rs}x{cs}")
    if rs % rd or cs % cd:
        raise Wam4dError(f"teacher grid {rs}x{cs} cannot be pooled onto the WAM grid {rd}x{cd} by "
                         "whole factors; choose train.image_size (WAM grid = image / patch) or the "
                         "teacher input size so that the teacher grid is a multiple of the WAM grid")
    if (rs, cs) == (rd, cd):
        return tokens
    lead, d = tokens.shape[:-2], tokens.shape[-1]
    x = tokens.reshape(-1, rs, cs, d).permute(0, 3, 1, 2)
    x = F.avg_pool2d(x, kernel_size=(rs // rd, cs // cd))
    return x.permute(0, 2, 3, 1).reshape(*lead, rd * cd, d)


def latent_frame_groups(n_frames: int, temporal_factor: int) -> list[list[int]]:
    """Which window frames each latent frame stands for (the grouping rule).

    Factor 1: frame ``f`` is latent ``f``. Factor ``k > 1`` (a causal video VAE,
    e.g. Wan's 4x): latent 0 is frame 0 alone, latent ``j >= 1`` covers frames
    ``k(j-1)+1 .. kj``; its teacher target is the mean over those frames. The
    window must hold ``1 + k * m`` frames.
    """
    if temporal_factor == 1:
        return [[f] for f in range(n_frames)]
    if n_frames < 1 or (n_frames - 1) % temporal_factor:
        raise Wam4dError(f"a latent encoder with temporal factor {temporal_factor} needs 1 + "
                         f"{temporal_factor}*m frames per window, got {n_frames}; change "
                         "train.future_frames")
    groups = [[0]]
    for j in range(1, 1 + (n_frames - 1) // temporal_factor):
        groups.append(list(range(temporal_factor * (j - 1) + 1, temporal_factor * j + 1)))
    return groups


def group_frames(tokens: torch.Tensor, groups: list[list[int]]) -> torch.Tensor:
    """[B, F, N, D] window frames -> [B, len(groups), N, D] by averaging each group."""
    if all(len(g) == 1 for g in groups) and [g[0] for g in groups] == list(range(tokens.shape[1])):
        return tokens
    return torch.stack([tokens[:, g].mean(dim=1) for g in groups], dim=1)


# ------------------------------------------------------------------ losses


@dataclass(frozen=True)
class LossOptions:
    """The resolved loss form (see :data:`VARIANTS`)."""

    prenorm: bool = True  # l2-normalise tokens before frame differences (paper)
    src_topk: float = 0.0  # fraction of source tokens kept by teacher motion; 0 = all, uniform
    tau_src: float = 3.0  # temperature of the source-weight softmax
    dest_prior: float = 0.0  # fraction of smallest-norm destination tokens in the prior; 0 = off
    tau_dest: float = 3.0  # temperature of the destination-prior softmax
    dest_scale: float = 1.0  # the official release multiplies L_dest by 0.5
    tau_sim: float = 0.1
    motion_mask: bool = False  # L_motion only over entries where the teacher moves
    motion_threshold: float = 1e-3  # relative teacher motion below which an entry is static
    eps: float = 1e-8


VARIANTS: dict[str, dict[str, Any]] = {
    "paper": {},
    "official_fastwam": {"prenorm": False, "src_topk": 0.2, "dest_prior": 0.2, "dest_scale": 0.5,
                         "eps": 1e-6},
    "official_lingbot": {"prenorm": False, "src_topk": 0.3, "dest_scale": 0.5},
}


def resolve_options(align: Any, *, exact_static: bool = False) -> LossOptions:
    """LossOptions from an AlignConfig: the variant's values, then explicit overrides.

    ``motion_mask: null`` switches the mask on for teachers whose static tokens
    are exactly constant (``exact_static``), where ``1 - cos`` of a zero
    difference is a constant without gradient.
    """
    if align.variant not in VARIANTS:
        raise ConfigError(f"train.align.variant: {align.variant!r}; choose {', '.join(VARIANTS)}")
    values: dict[str, Any] = {**VARIANTS[align.variant], "tau_sim": align.tau_sim,
                              "motion_mask": bool(exact_static)}
    for f in dataclasses.fields(LossOptions):
        override = getattr(align, f.name, None)
        if override is not None and f.name != "tau_sim":
            values[f.name] = override
    return LossOptions(**values)


def moving_entries(z: torch.Tensor, threshold: float) -> torch.Tensor:
    """Bool [B, F-1, N]: the teacher token moves between consecutive frames.

    Moving means ``||z_{f+1} - z_f|| > threshold * (||z_f|| + ||z_{f+1}||) / 2``
    on the raw (unprojected) teacher tokens: a static token of an exact teacher
    has a difference of exactly zero, so any positive threshold excludes it.
    """
    diff = (z[:, 1:] - z[:, :-1]).norm(dim=-1)
    scale = 0.5 * (z[:, 1:].norm(dim=-1) + z[:, :-1].norm(dim=-1))
    return diff > threshold * scale


def motion_loss(h: torch.Tensor, z: torch.Tensor, *, prenorm: bool = True,
                eps: float = 1e-8, moving: torch.Tensor | None = None) -> torch.Tensor:
    """L_motion (eq. 5) for projected student ``h`` and teacher ``z`` tokens [B, F, N, d].

    With ``moving`` (bool [B, F-1, N]) the mean runs over the moving entries only
    (zero, with the graph kept, when none moves).
    """
    if h.shape[1] < 2:
        raise Wam4dError("L_motion needs at least 2 frames per window; raise train.future_frames")
    if z.requires_grad and torch.is_grad_enabled():  # both sides differentiated: plain autograd
        if prenorm:
            h, z = F.normalize(h, dim=-1), F.normalize(z, dim=-1)
        dh, dz = h[:, 1:] - h[:, :-1], z[:, 1:] - z[:, :-1]
        cos = (dh * dz).sum(-1) / (dh.norm(dim=-1) * dz.norm(dim=-1) + eps)
    else:  # the teacher is fixed (training): the same values, closed-form backward passes
        if prenorm:
            h, z = unit_rows(h), F.normalize(z, dim=-1)
        cos = cosine_to_fixed(h[:, 1:] - h[:, :-1], z[:, 1:] - z[:, :-1], eps)
    if moving is None:
        return (1.0 - cos).mean()
    m = moving.to(cos.dtype)
    return ((1.0 - cos) * m).sum() / m.sum().clamp_min(1.0)


def topk_softmax(score: torch.Tensor, fraction: float, tau: float, *, largest: bool,
                 eps: float) -> torch.Tensor:
    """[B, N] probabilities: a softmax of ``score / tau`` over the top (or bottom)
    ``ceil(fraction * N)`` tokens, zero elsewhere, renormalised with ``eps``
    (the official release's form)."""
    n = score.shape[-1]
    k = max(1, min(n, math.ceil(fraction * n)))
    idx = score.topk(k, dim=-1, largest=largest).indices
    logits = torch.full_like(score, float("-inf")).scatter(-1, idx, score.gather(-1, idx) / tau)
    prob = logits.softmax(dim=-1)
    return prob / (prob.sum(dim=-1, keepdim=True) + eps)


def source_weights(z: torch.Tensor, opts: LossOptions) -> torch.Tensor:
    """Per-source weights [B, N]: uniform, or a softmax over the top moving tokens.

    Teacher motion of token i = mean over frame pairs of ``||z_{f+1,i} - z_{f,i}||``,
    on the same (pre-normalised or not) features as L_motion.
    """
    b, _, n, _ = z.shape
    if opts.src_topk <= 0:
        return torch.full((b, n), 1.0 / n, dtype=z.dtype, device=z.device)
    zz = F.normalize(z, dim=-1) if opts.prenorm else z
    motion = (zz[:, 1:] - zz[:, :-1]).norm(dim=-1).mean(dim=1)  # [B, N]
    return topk_softmax(motion, opts.src_topk, opts.tau_src, largest=True, eps=opts.eps)


def destination_target(z_src: torch.Tensor, z_dest: torch.Tensor, z_dest_raw: torch.Tensor,
                       opts: LossOptions) -> torch.Tensor:
    """Teacher distribution q_z [B, N, N] over destination tokens for each source token.

    With ``dest_prior`` the prior (a softmax at ``tau_dest`` over the smallest-norm
    raw destination tokens) enters the logits as ``log(prior + 1e-6)``.
    """
    logits = z_src @ z_dest.transpose(-1, -2) / opts.tau_sim
    if opts.dest_prior > 0:
        prior = topk_softmax(z_dest_raw.norm(dim=-1), opts.dest_prior, opts.tau_dest,
                             largest=False, eps=opts.eps)
        logits = logits + torch.log(prior + 1e-6)[:, None, :]
    return logits.softmax(dim=-1)


def destination_loss(h: torch.Tensor, z: torch.Tensor, opts: LossOptions) -> torch.Tensor:
    """L_dest (eq. 8): source = first frame, destination = last frame of [B, F, N, d].

    Only the frames the loss reads are normalised, and the teacher's side (its
    distribution q_z, the entropy term of the KL and the source weights) is
    computed without a graph when ``z`` needs no gradient: the same loss, with a
    third of the student-side work of normalising every frame.
    """
    h_src = F.normalize(h[:, 0], dim=-1, eps=opts.eps)
    with torch.set_grad_enabled(torch.is_grad_enabled() and z.requires_grad):
        z_src = F.normalize(z[:, 0], dim=-1, eps=opts.eps)
        z_dest = F.normalize(z[:, -1], dim=-1, eps=opts.eps)
        q = destination_target(z_src, z_dest, z[:, -1], opts)
        q_log_q = (q * q.clamp_min(1e-30).log()).sum(dim=-1)  # [B, N]
        w = source_weights(z, opts)
    log_p = (h_src @ z_dest.transpose(-1, -2) / opts.tau_sim).log_softmax(dim=-1)
    kl = q_log_q - (q * log_p).sum(dim=-1)  # [B, N]
    # sum over batch and sources over the total weight (the release's form; exactly the
    # batch mean of per-sample averages for uniform weights)
    norm = w.sum() + (opts.eps if opts.src_topk > 0 else 0.0)
    return opts.dest_scale * (w * kl).sum() / norm


# --------------------------------------------------------------- aligner


class Aligner(nn.Module):
    """P_h (trainable) and P_z (frozen) with both losses on matched tokens."""

    def __init__(self, student_dim: int, teacher_dim: int, *, proj_dim: int, student_hidden: int,
                 teacher_hidden: int, projector_seed: int, options: LossOptions):
        super().__init__()
        self.options = options
        self.p_h = make_projector(student_dim, student_hidden, proj_dim)
        self.p_z = frozen_projector(teacher_dim, teacher_hidden, proj_dim, projector_seed)

    def train(self, mode: bool = True) -> Aligner:
        super().train(mode)
        self.p_z.eval()
        return self

    def teacher_hash(self) -> str:
        return module_hash(self.p_z)

    def forward(self, h: torch.Tensor, z: torch.Tensor) -> dict[str, torch.Tensor]:
        """Losses for student video tokens h [B, F, N, dh] and matched teacher z [B, F, N, dz]."""
        if h.shape[:3] != z.shape[:3]:
            raise Wam4dError(f"alignment: student tokens {tuple(h.shape[:3])} and teacher tokens "
                             f"{tuple(z.shape[:3])} (batch, frames, tokens) do not match")
        # projections and losses in float32 even under bf16 autocast (small, precision-sensitive)
        with torch.autocast(h.device.type, enabled=False):
            with torch.no_grad():
                zp = self.p_z(z.detach().to(self.p_z[0].weight.dtype))
            hp = self.p_h(h.to(self.p_h[0].weight.dtype))
            o = self.options
            moving = moving_entries(z.detach().float(), o.motion_threshold) if o.motion_mask else None
            out = {"motion": motion_loss(hp, zp, prenorm=o.prenorm, eps=o.eps, moving=moving),
                   "dest": destination_loss(hp, zp, o)}
            if moving is not None:
                out["motion_moving"] = moving.float().mean()  # share of entries L_motion averages
            return out
