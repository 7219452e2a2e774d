"""``wam_dit``: a joint video-action diffusion transformer (the World Action Model).

One sequence holds the video tokens (the clean current frame followed by the
noisy future frames, each patchified into ``rows x cols`` tokens), a task token
(the instruction embedding), a state token (proprioception only), optionally an
observation token (``obs_token: keypoints``: the current frame's spatial-softmax
keypoint coordinates, :mod:`wam4d.models.keypoints`) and the noisy action-chunk
tokens (``obs_cond: keypoints`` adds such keypoint features to the action side's modulation
instead). Every block is a pre-norm transformer block with adaLN-zero
modulation from the flow time and the instruction; the video and the
action/conditioning tokens have their own modulation and MLP weights (the
attention is shared), in the spirit of a mixture-of-transformers WAM.

Training is rectified flow on both modalities with one time ``t`` per sample:
``x_t = (1 - t) x + t eps`` and the losses are on the velocity ``eps - x``
(``L_latent`` on the future-frame targets, ``L_action`` on the action chunk).
By default the video target ``x`` is the change of each future frame from the
current one (``video_target: residual``) and the video head predicts that
clean target, the velocity following from ``x_t`` (``video_prediction: x``):
a velocity head would have to carry the noise of 192-d pixel patches through
a 128-wide network, which it cannot, while an x-head that outputs zero already
predicts "nothing moves". Positions are 3-D rotary angles over (frame, row,
col) inside attention (``pos_embed: rope``, as in Wan) rather than an absolute
code added to every token (``sincos``), so that a block's tokens do not carry
their grid position for free.

Attention is ``joint`` (all tokens see all tokens) or ``causal`` (frame-causal:
video frame ``f`` sees frames ``<= f``; task and state tokens belong to frame 0;
action tokens see everything and are seen by no video token).

The latent encoder is pluggable (:class:`PixelLatent` by default: normalised
pixels, so no VAE weights are needed). An encoder that compresses time reports
``temporal_factor``; see :func:`wam4d.train.align.latent_frame_groups` for how
teacher frames are matched to its latent frames.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import nn

from wam4d.configtools import ConfigError
from wam4d.models.flow import FlowBackbone
from wam4d.models.keypoints import KeypointEncoder


@dataclass(frozen=True)
class WamDiTConfig:
    """Architecture of a :class:`WamDiT` (stored in every checkpoint)."""

    image_h: int = 64
    image_w: int = 64
    channels: int = 3
    patch: int = 8
    future_frames: int = 2
    action_dim: int = 4
    action_chunk: int = 8
    state_dim: int = 8
    text_dim: int = 512
    width: int = 128
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    attention: Literal["joint", "causal"] = "joint"
    pos_embed: Literal["rope", "sincos"] = "rope"
    video_target: Literal["residual", "frame"] = "residual"
    video_prediction: Literal["x", "velocity"] = "x"
    # "keypoints": one more conditioning token, the current frame's keypoint coordinates, so that
    # the action tokens get object positions without finding them through attention.
    obs_token: Literal["none", "keypoints"] = "none"
    # "keypoints": the current frame's keypoint features are added to the conditioning that
    # modulates the action and conditioning tokens in every block (FiLM, as Diffusion Policy
    # conditions its U-Net), a path from the image to the actions that needs no attention.
    obs_cond: Literal["none", "keypoints"] = "none"
    # The generated target is divided by this so that it has unit RMS, like the noise it is
    # mixed with (a latent scaling factor); ``train.video_scale`` measures it on the data.
    target_scale: float = 1.0

    @property
    def grid(self) -> tuple[int, int]:
        return self.image_h // self.patch, self.image_w // self.patch

    @property
    def tokens_per_frame(self) -> int:
        rows, cols = self.grid
        return rows * cols

    @property
    def video_frames(self) -> int:
        """Video frames in the sequence: the clean current one plus the future ones."""
        return 1 + self.future_frames


# What a checkpoint written before a field existed was trained with.
LEGACY_FIELDS: dict[str, Any] = {"pos_embed": "sincos", "video_target": "frame",
                                 "video_prediction": "velocity"}

# Width, depth and heads of the size presets; everything else comes from the data.
PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {"width": 32, "depth": 2, "heads": 2, "mlp_ratio": 2.0},
    "small": {"width": 96, "depth": 3, "heads": 3},
    "default": {"width": 128, "depth": 4, "heads": 2},
    "base": {"width": 384, "depth": 12, "heads": 6},
    "large": {"width": 768, "depth": 24, "heads": 12},
    "xl": {"width": 1536, "depth": 30, "heads": 24},
}


class PixelLatent(nn.Module):
    """Identity latent: frames normalised to [-1, 1] are the latents (no time compression)."""

    temporal_factor = 1
    spatial_factor = 1

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        return frames

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        return latents.clamp(-1.0, 1.0)


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of flow times ``t`` in [0, 1] (scaled by 1000 like DiT)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32,
                                                           device=t.device) / half)
    args = (t.float() * 1000.0)[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return F.pad(emb, (0, dim % 2))


def sincos_2d(rows: int, cols: int, dim: int) -> torch.Tensor:
    """Fixed 2D sin/cos position table [rows*cols, dim], row-major like the tokens."""
    quarter = dim // 4
    omega = 1.0 / (10000 ** (torch.arange(quarter, dtype=torch.float32) / max(quarter, 1)))
    yy, xx = torch.meshgrid(torch.arange(rows, dtype=torch.float32),
                            torch.arange(cols, dtype=torch.float32), indexing="ij")
    parts = []
    for grid in (yy.reshape(-1), xx.reshape(-1)):
        out = grid[:, None] * omega[None]
        parts += [torch.sin(out), torch.cos(out)]
    table = torch.cat(parts, dim=1)
    return F.pad(table, (0, dim - table.shape[1]))


def rope_angles(frames: int, rows: int, cols: int, n_extra: int, head_dim: int,
                base: float = 100.0) -> torch.Tensor:
    """Rotary angles [T, head_dim / 2] for 3-D RoPE over (frame, row, col).

    The rotation pairs of a head are split between the three axes (a quarter
    to time, the rest shared by rows and columns); the video tokens come first,
    row-major per frame, then ``n_extra`` tokens (task, state, actions) with
    angle 0, i.e. no position.
    """
    pairs = head_dim // 2
    n_f = max(1, pairs // 4)
    n_r = (pairs - n_f) // 2
    n_c = pairs - n_f - n_r
    ff, rr, cc = torch.meshgrid(torch.arange(frames, dtype=torch.float32),
                                torch.arange(rows, dtype=torch.float32),
                                torch.arange(cols, dtype=torch.float32), indexing="ij")
    parts = []
    for pos, n in ((ff, n_f), (rr, n_r), (cc, n_c)):
        if n:
            inv = base ** (-torch.arange(n, dtype=torch.float32) / n)
            parts.append(pos.reshape(-1, 1) * inv[None])
    video = torch.cat(parts, dim=1)
    return torch.cat([video, torch.zeros(n_extra, pairs)], dim=0)


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate [B, H, T, hd] queries or keys by angles given as cos/sin [T, hd / 2]."""
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1)


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return torch.addcmul(shift, x, 1.0 + scale)


class Mlp(nn.Sequential):
    def __init__(self, width: int, hidden: int):
        super().__init__(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, width))


class Block(nn.Module):
    """Shared attention; per-modality adaLN-zero modulation and MLP (video | rest).

    Takes and returns the two token groups separately (video tokens first), so
    that only the attention input is concatenated; a hook on the block sees
    the video tokens as the first output.
    """

    def __init__(self, width: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.heads = heads
        hidden = int(width * mlp_ratio)
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.mlp_video = Mlp(width, hidden)
        self.mlp_rest = Mlp(width, hidden)
        self.ada_video = nn.Linear(width, 6 * width)
        self.ada_rest = nn.Linear(width, 6 * width)
        for ada in (self.ada_video, self.ada_rest):
            nn.init.zeros_(ada.weight)
            nn.init.zeros_(ada.bias)

    def forward(self, xv: torch.Tensor, xr: torch.Tensor, c: torch.Tensor,
                mask: torch.Tensor | None,
                rope: tuple[torch.Tensor, torch.Tensor] | None = None,
                c_rest: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``c`` modulates the video tokens, ``c_rest`` (default ``c``) the others."""
        mv = self.ada_video(c).unsqueeze(1).chunk(6, dim=-1)
        mr = self.ada_rest(c if c_rest is None else c_rest).unsqueeze(1).chunk(6, dim=-1)
        n_video = xv.shape[1]
        h = torch.cat([_modulate(self.norm(xv), mv[0], mv[1]),
                       _modulate(self.norm(xr), mr[0], mr[1])], dim=1)
        b, n, d = h.shape
        q, k, v = self.qkv(h).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        if rope is not None:
            q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        a = self.proj(a.transpose(1, 2).reshape(b, n, d))
        xv = torch.addcmul(xv, mv[2], a[:, :n_video])
        xr = torch.addcmul(xr, mr[2], a[:, n_video:])
        xv = torch.addcmul(xv, mv[5], self.mlp_video(_modulate(self.norm(xv), mv[3], mv[4])))
        xr = torch.addcmul(xr, mr[5], self.mlp_rest(_modulate(self.norm(xr), mr[3], mr[4])))
        return xv, xr


class FinalLayer(nn.Module):
    def __init__(self, width: int, out: int):
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.ada = nn.Linear(width, 2 * width)
        self.linear = nn.Linear(width, out)
        for layer in (self.ada, self.linear):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale = self.ada(c).unsqueeze(1).chunk(2, dim=-1)
        return self.linear(_modulate(self.norm(x), shift, scale))


class WamDiT(FlowBackbone, nn.Module):
    """The joint video-action DiT; see the module docstring for the token layout."""

    def __init__(self, cfg: WamDiTConfig, latent: nn.Module | None = None):
        super().__init__()
        check_config(cfg)
        self.cfg = cfg
        self.latent = latent if latent is not None else PixelLatent()
        d, p = cfg.width, cfg.patch
        self.patch_dim = p * p * cfg.channels
        self.rows, self.cols = cfg.grid
        self.n_frame = cfg.tokens_per_frame
        self.n_video = cfg.video_frames * self.n_frame
        self.patch_in = nn.Linear(self.patch_dim, d)
        self.action_in = nn.Linear(cfg.action_dim, d)
        self.state_in = nn.Linear(cfg.state_dim, d)
        self.text_in = nn.Linear(cfg.text_dim, d)
        self.text_cond = nn.Linear(cfg.text_dim, d)
        # conditioning tokens before the actions: task, state (, observation keypoints)
        self.n_cond = 2 + (cfg.obs_token != "none")
        self.obs_in = KeypointEncoder(cfg.channels, d) if cfg.obs_token == "keypoints" else None
        self.obs_film = KeypointEncoder(cfg.channels, d) if cfg.obs_cond == "keypoints" else None
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.pos_rest = nn.Parameter(torch.zeros(self.n_cond + cfg.action_chunk, d))
        nn.init.normal_(self.pos_rest, std=0.02)
        if cfg.pos_embed == "sincos":  # absolute position added to every video token
            self.register_buffer("pos_spatial", sincos_2d(self.rows, self.cols, d), persistent=False)
            self.pos_frame = nn.Parameter(torch.zeros(cfg.video_frames, 1, d))
            nn.init.normal_(self.pos_frame, std=0.02)
        else:  # rotary positions inside attention only (as in Wan): no absolute code in the tokens
            angles = rope_angles(cfg.video_frames, self.rows, self.cols, self.n_cond + cfg.action_chunk,
                                 d // cfg.heads)
            self.register_buffer("rope_cos", angles.cos(), persistent=False)
            self.register_buffer("rope_sin", angles.sin(), persistent=False)
        self.blocks = nn.ModuleList(Block(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.video_out = FinalLayer(d, self.patch_dim)
        self.action_out = FinalLayer(d, cfg.action_dim)
        self.register_buffer("attn_mask", self._mask(), persistent=False)

    # ----------------------------------------------------------------- layout
    def _mask(self) -> torch.Tensor | None:
        """Boolean [T, T] (True = may attend) for causal attention; None for joint."""
        if self.cfg.attention == "joint":
            return None
        cfg = self.cfg
        group = torch.cat([
            torch.arange(cfg.video_frames).repeat_interleave(self.n_frame),  # video frame f
            torch.zeros(self.n_cond, dtype=torch.long),  # task, state (, obs): with the current frame
            torch.full((cfg.action_chunk,), cfg.video_frames),  # actions: after every frame
        ])
        return group[None, :] <= group[:, None]

    def block_names(self) -> list[str]:
        """Names (``model.get_submodule(name)``) of the blocks an alignment hook may use."""
        return [f"blocks.{i}" for i in range(len(self.blocks))]

    def video_tokens(self, hidden: torch.Tensor) -> torch.Tensor:
        """Video tokens of a block output ([B, T, D], or the block's first output
        [B, n_video, D]) as [B, F_video, N, D] (no copy, no detach)."""
        b, _, d = hidden.shape
        return hidden[:, : self.n_video].reshape(b, self.cfg.video_frames, self.n_frame, d)

    @property
    def num_tokens(self) -> int:
        return self.n_video + self.n_cond + self.cfg.action_chunk

    @property
    def video_noise_shape(self) -> tuple[int, int, int]:
        return self.cfg.future_frames, self.n_frame, self.patch_dim

    # ------------------------------------------------------------ patch space
    def patchify(self, frames: torch.Tensor) -> torch.Tensor:
        """[B, F, C, H, W] -> [B, F, N, p*p*C] (tokens row-major)."""
        b, f, c, _, _ = frames.shape
        p = self.cfg.patch
        x = frames.reshape(b, f, c, self.rows, p, self.cols, p)
        return x.permute(0, 1, 3, 5, 4, 6, 2).reshape(b, f, self.n_frame, self.patch_dim)

    def unpatchify(self, tokens: torch.Tensor) -> torch.Tensor:
        """[B, F, N, p*p*C] -> [B, F, C, H, W]."""
        b, f = tokens.shape[:2]
        p, c = self.cfg.patch, self.cfg.channels
        x = tokens.reshape(b, f, self.rows, self.cols, p, p, c)
        return x.permute(0, 1, 6, 2, 4, 3, 5).reshape(b, f, c, self.rows * p, self.cols * p)

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """Normalised frames [B, F, C, H, W] -> latent patches [B, F, N, P]."""
        return self.patchify(self.latent.encode(frames))

    def decode_frames(self, patches: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        """Future patches [B, Ff, N, P] -> frames [B, Ff, C, H, W] (``cond``, the current
        frame's patches, matters only to a latent that decodes causally)."""
        return self.latent.decode(self.unpatchify(patches))

    # ---------------------------------------------------------------- forward
    def forward(self, cond: torch.Tensor, video_t: torch.Tensor, actions_t: torch.Tensor,
                state: torch.Tensor, text: torch.Tensor, t: torch.Tensor,
                t_action: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Velocities for noisy future targets and actions.

        cond [B, N, P] clean current-frame patches; video_t [B, Ff, N, P] noisy
        future targets (:meth:`future_target`); actions_t [B, chunk, A] noisy (normalised) actions;
        state [B, S] normalised proprio; text [B, text_dim]; t [B] in [0, 1], the flow time of
        the video; ``t_action`` [B] that of the actions (default ``t``: training may draw the
        two apart, sampling runs them together).
        Returns (video velocity [B, Ff, N, P], action velocity [B, chunk, A]).
        """
        b = cond.shape[0]
        frames = torch.cat([cond[:, None], video_t], dim=1)  # [B, F, N, P]
        xv = self.patch_in(frames)
        rope = None
        if self.cfg.pos_embed == "sincos":
            xv = xv + self.pos_frame + self.pos_spatial
        else:
            rope = (self.rope_cos, self.rope_sin)
        conds = [self.text_in(text)[:, None], self.state_in(state)[:, None]]
        if self.obs_in is not None:
            conds.append(self.obs_in(self.unpatchify(cond[:, None])[:, 0])[:, None])
        rest = torch.cat([*conds, self.action_in(actions_t)], dim=1) + self.pos_rest
        xv = xv.reshape(b, self.n_video, -1)
        text_c = self.text_cond(text)
        c = self.time_mlp(timestep_embedding(t, self.cfg.width)) + text_c
        c_rest = (c if t_action is None or t_action is t
                  else self.time_mlp(timestep_embedding(t_action, self.cfg.width)) + text_c)
        if self.obs_film is not None:
            c_rest = c_rest + self.obs_film(self.unpatchify(cond[:, None])[:, 0])
        for block in self.blocks:
            xv, rest = block(xv, rest, c, self.attn_mask, rope, c_rest)
        video = self.video_out(xv[:, self.n_frame:], c).reshape(video_t.shape)
        if self.cfg.video_prediction == "x":
            # the head predicts the clean target; the velocity follows from x_t = (1-t) x + t eps
            video = self.velocity_from_x(video_t, video, t)
        action = self.action_out(rest[:, self.n_cond:], c_rest)
        return video, action


def check_config(cfg: WamDiTConfig) -> None:
    """Fail early, naming the field, on shapes the model cannot build."""
    where = "train.preset (wam_dit)"
    if cfg.image_h % cfg.patch or cfg.image_w % cfg.patch:
        raise ConfigError(f"{where}: image {cfg.image_h}x{cfg.image_w} is not a multiple of the "
                          f"patch size {cfg.patch}; choose train.image_size accordingly")
    if cfg.width % cfg.heads or (cfg.width // cfg.heads) % 2:
        raise ConfigError(f"{where}: width {cfg.width} must split into {cfg.heads} heads of even size")
    if cfg.attention not in ("joint", "causal"):
        raise ConfigError(f"{where}: attention {cfg.attention!r} is not 'joint' or 'causal'")
    choices = {"pos_embed": ("rope", "sincos"), "video_target": ("residual", "frame"),
               "video_prediction": ("x", "velocity"), "obs_token": ("none", "keypoints"),
               "obs_cond": ("none", "keypoints")}
    if not cfg.target_scale > 0:
        raise ConfigError(f"{where}: target_scale {cfg.target_scale} must be > 0")
    for name, valid in choices.items():
        if getattr(cfg, name) not in valid:
            raise ConfigError(f"{where}: {name} {getattr(cfg, name)!r} is not one of {valid}")


def build_wam_dit(preset: str = "default", **overrides: Any) -> WamDiT:
    """Build a :class:`WamDiT` from a size preset and data-derived fields."""
    if preset not in PRESETS:
        raise ConfigError(f"train.preset: unknown wam_dit preset {preset!r}; "
                          f"available: {', '.join(PRESETS)}")
    fields = {f.name for f in dataclasses.fields(WamDiTConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ConfigError(f"wam_dit: unknown option(s) {unknown}; valid: {sorted(fields)}")
    return WamDiT(WamDiTConfig(**{**PRESETS[preset], **overrides}))


def config_from_checkpoint(data: dict[str, Any]) -> WamDiTConfig:
    """The config a checkpoint recorded; fields it predates take their old behaviour."""
    return WamDiTConfig(**{**LEGACY_FIELDS, **data})


def from_checkpoint_config(data: dict[str, Any]) -> WamDiT:
    """A freshly initialised :class:`WamDiT` of the architecture a checkpoint recorded."""
    return WamDiT(config_from_checkpoint(data))
