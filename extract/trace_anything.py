"""The Trace Anything teacher: features of the released 4D trajectory-field model.

Each clip (one camera) is resized to the configured landscape size, scaled to
``pixel_range`` and run jointly through the network of
:mod:`wam4d.extract.trace_anything_layers` (batch size 1), each frame at the
clip time its clip policy gives it. The feature ``dec`` is the last decoder
layer after its norm, ``[T, (H/16)(W/16), 1024]`` for the full model, tokens
row-major. Features depend on the whole clip, so the extraction job's clip
policy is part of the cache identity.

The two official users feed the model differently, and both are options:
Trace Anything's own inference script scales pixels to [-1, 1] (the default)
and runs the model in fp32 with only the attention under bf16 autocast
(``precision: official``, the default on CUDA); 4D-WAM's released extraction
feeds pixels in [0, 1] without normalisation (``pixel_range: [0, 1]``; with
``extract.clip_policy: whole_segment`` it reproduces the caches behind its
released checkpoints).

Weights are the user's copy of ``trace_anything.pt`` (``weights: PATH``); a
bare state dict, a ``{"state_dict": ...}`` wrapper and a ``net.`` prefix are
accepted, prediction-head keys are ignored. ``init: random`` (seeded) runs the
same network without weights, for cost benchmarks and tests. The fingerprint
records every option (the weights path made absolute) and the file's sha256,
so online training can rebuild the teacher and check a moved file.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import pickle
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

from wam4d.configtools import ConfigError, field
from wam4d.errors import Wam4dError
from wam4d.extract.teacher import Clip, Teacher, plan_clips
from wam4d.extract.trace_anything_layers import (
    PRESETS,
    TraceAnythingNet,
    build_net,
    init_random,
)
from wam4d.progress import get_logger

log = get_logger("wam4d.extract.trace_anything")

FEATURE = "dec"
LIMIT_FIX = ("use extract.clip_policy: balanced_disjoint with a smaller extract.clip_frames, or "
             "raise max_frames (0 = any length) if the device has the memory")
# Checkpoint keys of the prediction heads (and their aliases); not needed for features.
HEAD_PREFIXES = ("ds_head_", "time_head.", "track_head.", "local_head.")
WRAPPER_PREFIX = "net."
PIXEL_RANGES = ((-1.0, 1.0), (0.0, 1.0))


@dataclass(frozen=True)
class TraceAnythingConfig:
    """Options of the ``trace_anything`` teacher (``extract.teacher_args``)."""

    preset: Literal["full", "small", "tiny"] = field(
        "full", doc="network sizes: full = the released model; small = ViT-S width, 12 + 12 blocks "
        "(CPU cost studies, random init only); tiny = same structure for tests")
    weights: str = field("", doc="path to trace_anything.pt (state dict); required unless init: random")
    init: Literal["weights", "random"] = field(
        "weights", doc="weights: load `weights`; random: seeded random init (cost benchmarks only)")
    seed: int = field(0, doc="seed of init: random")
    height: int = field(256, min=16, doc="input height in pixels (multiple of 16; 4D-WAM: 256 or 128)")
    width: int = field(320, min=16, doc="input width in pixels (multiple of 16, >= height)")
    device: Literal["auto", "cpu", "cuda"] = field("auto", doc="auto = cuda when available")
    pixel_range: tuple[float, float] = field(
        [-1.0, 1.0], doc="network input range: [-1, 1] (Trace Anything's inference) or [0, 1] "
        "(4D-WAM's released extraction, no normalisation)")
    precision: Literal["auto", "fp32", "official", "bf16"] = field(
        "auto", doc="official = fp32 with only attention in bf16 autocast; bf16 = the whole "
        "network under bf16 autocast; auto = official on CUDA, fp32 on CPU")
    max_frames: int = field(0, min=0, doc="longest clip accepted, checked before any work (a "
                            "memory guard); 0 = any length")
    encoder_batch: int = field(16, min=1, doc="frames per encoder forward (memory only)")

    def check(self, where: str) -> None:
        if tuple(self.pixel_range) not in PIXEL_RANGES:
            raise ConfigError(
                f"extract.teacher_args.pixel_range: {list(self.pixel_range)} is not supported "
                f"({where}); use [-1, 1] (Trace Anything's own inference, the default) or [0, 1] "
                "(4D-WAM's released extraction)")
        for name in ("height", "width"):
            value = getattr(self, name)
            if value % 16:
                raise ConfigError(f"{where}.{name}: {value} is not a multiple of 16 (the patch size)")
        if self.width < self.height:
            raise ConfigError(f"{where}: the input must be landscape (width >= height), got "
                              f"{self.height}x{self.width}; swap height and width")
        if self.init == "weights" and not self.weights:
            raise ConfigError(
                f"{where}.weights: no Trace Anything weights given. Set weights: /path/to/"
                "trace_anything.pt (the released checkpoint), or init: random to run the network "
                "with random weights (for cost benchmarks; its features mean nothing)")
        if self.init == "random" and self.weights:
            raise ConfigError(f"{where}: weights is set ({self.weights}) but init is random; "
                              "remove one of them")


# ----------------------------------------------------------------------------
# Checkpoint loading
# ----------------------------------------------------------------------------

def file_sha256(path: str | Path, block: int = 1 << 23) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            digest.update(chunk)
    return digest.hexdigest()


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of a checkpoint file, unwrapped (``state_dict`` wrapper, ``net.`` prefix).

    Loads with ``weights_only=True`` (no code from the file runs) and memory-maps
    when the file format allows it.
    """
    path = Path(path)
    if not path.is_file():
        raise Wam4dError(f"Trace Anything weights {path}: no such file; download "
                         "trace_anything.pt and set extract.teacher_args.weights to its path")
    try:
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError as err:
            if "mmap" not in str(err):
                raise
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as err:
        raise Wam4dError(f"Trace Anything weights {path}: cannot be read as a plain tensor state "
                         f"dict with weights_only=True ({err}). Pass trace_anything.pt as "
                         "released (or a state dict saved with torch.save)") from err
    if isinstance(obj, Mapping) and isinstance(obj.get("state_dict"), Mapping):
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping):
        raise Wam4dError(f"Trace Anything weights {path}: expected a state dict (mapping of "
                         f"names to tensors), got {type(obj).__name__}")
    state: dict[str, torch.Tensor] = {}
    for key, value in obj.items():
        name = key[len(WRAPPER_PREFIX):] if key.startswith(WRAPPER_PREFIX) else key
        if not isinstance(value, torch.Tensor):
            raise Wam4dError(f"Trace Anything weights {path}: entry {key!r} is a "
                             f"{type(value).__name__}, not a tensor")
        state[name] = value
    return state


def _names(keys: list[str], limit: int = 12) -> str:
    shown = ", ".join(keys[:limit])
    return shown + (f" ... and {len(keys) - limit} more" if len(keys) > limit else "")


def check_state_dict(state: Mapping[str, torch.Tensor], net: TraceAnythingNet, path: str,
                     preset: str) -> tuple[dict[str, torch.Tensor], list[str]]:
    """Split ``state`` into the network's tensors and the ignored head keys.

    Every encoder/decoder tensor must be present with the model's shape; any
    other key that is not a prediction head is an error. The error names them.
    """
    expected = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    heads = sorted(k for k in state if k.startswith(HEAD_PREFIXES))
    missing = sorted(k for k in expected if k not in state)
    unexpected = sorted(k for k in state if k not in expected and not k.startswith(HEAD_PREFIXES))
    wrong = sorted(f"{k} (file {list(state[k].shape)}, model {list(expected[k])})"
                   for k in expected if k in state and tuple(state[k].shape) != expected[k])
    not_float = sorted(k for k in expected if k in state and not state[k].is_floating_point())
    problems = []
    if missing:
        problems.append(f"missing {len(missing)} key(s): {_names(missing)}")
    if wrong:
        problems.append(f"wrong shape: {_names(wrong)}")
    if not_float:
        problems.append(f"not floating point: {_names(not_float)}")
    if unexpected:
        problems.append(f"unexpected {len(unexpected)} key(s): {_names(unexpected)}")
    if problems:
        raise Wam4dError(
            f"Trace Anything weights {path} do not match the '{preset}' network: "
            + "; ".join(problems)
            + ". Use the released trace_anything.pt with preset: full (prediction-head keys "
            "ds_head_* are ignored), or a state dict saved from this network's preset")
    return {k: state[k] for k in expected}, heads


# ----------------------------------------------------------------------------
# The teacher
# ----------------------------------------------------------------------------

def resolve_device(name: str) -> torch.device:
    """``auto``/``cuda`` -> this process's GPU (``LOCAL_RANK`` under torchrun), else the CPU."""
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise Wam4dError("extract.teacher_args.device: cuda was requested but no CUDA device is "
                         "available; use device: cpu or auto")
    return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")) % torch.cuda.device_count())


def resolve_precision(name: str, device: torch.device) -> str:
    """``auto`` -> ``official`` (Trace Anything's recipe) on CUDA, ``fp32`` elsewhere."""
    if name != "auto":
        return name
    return "official" if device.type == "cuda" else "fp32"


class TraceAnythingTeacher(Teacher):
    """Trace Anything (the released 4D trajectory-field model): decoder features per clip."""

    name = "trace_anything"
    Config = TraceAnythingConfig
    needs_geometry = False

    def __init__(self, config: TraceAnythingConfig):
        if config.weights:  # recorded absolute, so that a run from another directory finds it
            config = replace(config, weights=str(Path(config.weights).absolute()))
        super().__init__(config)
        self.spec = PRESETS[config.preset]
        self.device = resolve_device(config.device)
        self.precision = resolve_precision(config.precision, self.device)
        if config.init == "weights" and not Path(config.weights).is_file():
            raise Wam4dError(f"extract.teacher_args.weights: {config.weights} does not exist; "
                             "download trace_anything.pt and give its path")
        self._net: TraceAnythingNet | None = None
        self._weights_sha256: str | None = None
        self.ignored_keys: list[str] = []

    # -- the network ---------------------------------------------------------
    @property
    def net(self) -> TraceAnythingNet:
        """The frozen network in eval mode on the teacher's device (built on first use)."""
        if self._net is None:
            self._net = self._build()
        return self._net

    def _build(self) -> TraceAnythingNet:
        cfg = self.config
        if cfg.init == "random":
            net = init_random(build_net(self.spec, "cpu"), cfg.seed)
        else:
            net = build_net(self.spec, "meta")
            state, self.ignored_keys = check_state_dict(
                read_state_dict(cfg.weights), net, cfg.weights, cfg.preset)
            net.load_state_dict(state, strict=True, assign=True)
            net = net.float()
            if self.ignored_keys:
                log.info("ignored %d prediction-head tensors of %s (%s...)",
                         len(self.ignored_keys), cfg.weights, self.ignored_keys[0])
        net.set_attention_dtype(torch.bfloat16 if self.precision == "official" else None)
        return net.to(self.device).eval().requires_grad_(False)

    def weights_sha256(self) -> str:
        if self._weights_sha256 is None:
            self._weights_sha256 = file_sha256(self.config.weights)
        return self._weights_sha256

    # -- Teacher interface ---------------------------------------------------
    def fingerprint(self) -> dict[str, Any]:
        cfg = self.config
        weights: dict[str, Any]
        if cfg.init == "random":
            weights = {"init": "random", "seed": cfg.seed}
        else:
            weights = {"init": "weights", "sha256": self.weights_sha256()}
        return {
            **super().fingerprint(),
            "preset": cfg.preset,
            "architecture": asdict(self.spec),
            "weights": weights,
            "input": {"height": cfg.height, "width": cfg.width,
                      "resize": "bilinear, antialiased", "pixels": self.pixels},
            "precision": self.precision,
            "feature": {FEATURE: "final decoder layer after dec_norm"},
            "batch": "one clip jointly",
        }

    def grid(self, height: int, width: int) -> tuple[int, int]:
        """The grid of the configured input size (frames are resized to it)."""
        return self.config.height // self.spec.patch, self.config.width // self.spec.patch

    def feature_dims(self) -> dict[str, int]:
        return {FEATURE: self.spec.dim}

    @property
    def pixels(self) -> str:
        low, high = self.config.pixel_range
        return f"[{low:g}, {high:g}]"

    def preprocess(self, frames: np.ndarray) -> torch.Tensor:
        """uint8 ``[T, H, W, 3]`` -> float32 ``[T, 3, height, width]`` in ``pixel_range`` on the device."""
        x = torch.from_numpy(np.ascontiguousarray(frames)).to(self.device)
        x = x.permute(0, 3, 1, 2).to(torch.float32) / 255.0
        size = (self.config.height, self.config.width)
        if tuple(x.shape[-2:]) != size:
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
        if self.config.pixel_range[0] == 0.0:
            return x.clamp_(0.0, 1.0)
        return (x * 2.0 - 1.0).clamp_(-1.0, 1.0)

    def _check_clip(self, clip: Clip) -> np.ndarray:
        frames = np.asarray(clip.frames)
        where = f"episode {clip.episode}, camera {clip.camera}"
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
            raise Wam4dError(f"trace_anything ({where}): frames must be uint8 [T, H, W, 3], got "
                             f"{frames.dtype} {list(frames.shape)}")
        if len(frames) == 0:
            raise Wam4dError(f"trace_anything ({where}): the clip has no frames")
        if self.config.max_frames and len(frames) > self.config.max_frames:
            raise Wam4dError(f"trace_anything ({where}): clip of {len(frames)} frames is longer than "
                             f"max_frames={self.config.max_frames}; {LIMIT_FIX}")
        return frames

    def check_plan(self, provenance: dict[str, Any]) -> None:
        """Refuse, before any work, a clip policy whose clips exceed ``max_frames``."""
        limit = self.config.max_frames
        policy = (provenance.get("preprocessing") or {}).get("clip_policy")
        lengths = (provenance.get("dataset") or {}).get("episode_lengths") or []
        if not limit or policy is None:
            return
        for ep, length in enumerate(lengths):
            longest = max((len(ids) for ids in plan_clips(policy, int(length))), default=0)
            if longest > limit:
                raise Wam4dError(
                    f"trace_anything: episode {ep} gives a clip of {longest} frames under clip "
                    f"policy {policy}, longer than extract.teacher_args.max_frames={limit}; "
                    f"{LIMIT_FIX}")

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.precision == "bf16":
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def encode(self, clip: Clip) -> dict[str, np.ndarray]:
        frames = self._check_clip(clip)
        net = self.net
        with torch.inference_mode(), self._autocast():
            feats = net(self.preprocess(frames), encoder_batch=self.config.encoder_batch,
                        times=clip.frame_times())
        out = feats.float().cpu().numpy()
        if not np.isfinite(out).all():
            raise Wam4dError(f"trace_anything (episode {clip.episode}, camera {clip.camera}): "
                             "non-finite features; check the weights file and precision")
        return {FEATURE: out}


def state_dict_keys(preset: str = "full") -> Iterator[str]:
    """Names of the encoder/decoder tensors the checkpoint must provide."""
    yield from build_net(PRESETS[preset], "meta").state_dict().keys()
