"""The trained WAM as a policy: ``load_policy(run_dir_or_ckpt) -> Policy``.

A :class:`Policy` uses the EMA weights and everything the checkpoint recorded
(normalisation statistics, model input size, camera, instruction embedding),
so it needs neither the config nor the dataset. Images go in at the dataset
(rendering) resolution as uint8 [H, W, 3] and pass through :meth:`preprocess`,
the very transform of the training data pipeline.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wam4d.fingerprint import digest
from wam4d.models import rebuild_backbone
from wam4d.models.blocks import BlockCapture, block_names
from wam4d.models.checkpoint import file_sha256, load_verified, resolve
from wam4d.models.exported import WEIGHTS_FILE as EXPORTED_WEIGHTS
from wam4d.models.exported import is_exported, load_exported
from wam4d.models.inputs import Stats, normalise_frames, preprocess, resize_frames, to_uint8
from wam4d.models.text import embed_text


class Policy:
    """Inference wrapper around a trained backbone (see the module docstring)."""

    def __init__(self, state: dict[str, Any], path: Path, device: str = "cpu", sha256: str = ""):
        meta = state["meta"]
        self.path = path
        self.sha256 = sha256 or file_sha256(Path(path))  # the model's identity: its bytes
        self.meta = meta
        self.device = torch.device(device)
        self.model = rebuild_backbone(meta.get("backbone", "wam_dit"), meta["model_config"])
        mcfg = self.model.cfg
        weights = state["ema"] if state.get("ema") is not None else state.get("model")
        if weights is not None:  # None: weights loaded into ``self.model`` later (lerobot_policy_wam4d)
            self.model.load_state_dict(weights)
        self.model.to(self.device).eval()
        self.cfg = mcfg
        mean = state.get("mean_frame")  # absent in checkpoints written before it was recorded
        self.mean_frame: np.ndarray | None = None if mean is None else mean.numpy()
        self.stats = Stats.from_dict(meta["stats"])
        self.text_dim = int(meta["text"]["dim"])
        ds = meta["dataset"]
        self.step = int(state["step"])
        self.tasks: list[str] = list(meta["tasks"])
        self.instructions: list[str] = list(meta["instructions"])
        self.camera: str = ds["camera"]
        self.dataset_root: str = ds["root"]
        self.dataset_fps: float = float(ds["fps"])
        self.dataset_hw: tuple[int, int] = tuple(ds["frame_hw"])
        h, w = self.dataset_hw
        self.image_size: int | tuple[int, int] = h if h == w else (h, w)
        self.dataset_image_size = h if h == w else (h, w)
        self.model_hw: tuple[int, int] = tuple(meta["model_hw"])
        self.action_chunk = mcfg.action_chunk
        self.future_frames = mcfg.future_frames
        self.frame_stride = int(state["config"]["frame_stride"])
        # the model may see only some of the state's values (train.state_dims); callers pass all
        self.state_index: list[int] = list(ds.get("state_dims") or [])
        self.state_dim = int(ds.get("state_size") or mcfg.state_dim)
        self.ignores_state = float(meta.get("state_dropout", 0.0)) >= 1.0
        self.action_dim = mcfg.action_dim
        self.mode = meta["mode"]
        self.cache_fingerprint = (meta.get("cache") or {}).get("fingerprint")
        # a path and step can be retrained (--overwrite): the bytes name the model
        self.fingerprint = digest({"path": str(path), "step": self.step, "sha256": self.sha256})
        self._text_cache: dict[str, torch.Tensor] = {}

    # ------------------------------------------------------------ inputs
    def preprocess(self, image: np.ndarray) -> torch.Tensor:
        """uint8 [H, W, 3] (or [..., H, W, 3]) -> float [..., 3, h, w] in [-1, 1], as in training."""
        return preprocess(image, self.model_hw)

    def resize(self, image: np.ndarray) -> np.ndarray:
        """uint8 frames at the model resolution (for comparing with :meth:`predict_video`)."""
        return resize_frames(np.asarray(image, dtype=np.uint8), self.model_hw)

    def _text(self, instruction: str) -> torch.Tensor:
        if instruction not in self._text_cache:
            self._text_cache[instruction] = torch.from_numpy(embed_text(instruction, self.text_dim))
        return self._text_cache[instruction]

    def _inputs(self, images: np.ndarray, states: np.ndarray, instructions: list[str]
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        images = np.asarray(images, dtype=np.uint8)
        if images.shape[-3:-1] != self.dataset_hw:
            raise ValueError(f"policy expects images of {self.dataset_hw[0]}x{self.dataset_hw[1]} "
                             f"(the dataset resolution), got {images.shape}")
        frames = self.preprocess(images)[:, None]  # [B, 1, 3, h, w]
        cond = self.model.encode_frames(frames.to(self.device))[:, 0]
        states = np.asarray(states, dtype=np.float32).reshape(len(images), -1)
        if states.shape[1] != self.state_dim:
            raise ValueError(f"policy expects a {self.state_dim}-d state, got {states.shape[1]}")
        if self.state_index:
            states = states[:, self.state_index]
        if self.ignores_state:  # trained on the mean state only (train.state_dropout = 1)
            states = np.broadcast_to(self.stats.state_mean, states.shape).astype(np.float32)
        state = torch.from_numpy(self.stats.norm_state(states)).to(self.device)
        text = torch.stack([self._text(s) for s in instructions]).to(self.device)
        return cond, state, text

    # ------------------------------------------------------------ inference
    @torch.no_grad()
    def act_batch(self, images: np.ndarray, states: np.ndarray, instructions: list[str], *,
                  flow_steps: int = 10, seed: int | Sequence[int] = 0) -> np.ndarray:
        """Action chunks [B, chunk, A] (unnormalised) for a batch of observations.

        ``seed`` is one for the batch, or one per observation: row b then starts from the
        noise :meth:`act` draws for ``seed[b]`` (rows of a batch belong to different
        episodes, whose noise must not depend on what else is in the batch)."""
        cond, state, text = self._inputs(images, states, instructions)
        gens: torch.Generator | list[torch.Generator]
        if isinstance(seed, Sequence):
            gens = [torch.Generator(device=self.device).manual_seed(int(s)) for s in seed]
        else:
            gens = torch.Generator(device=self.device).manual_seed(int(seed))
        _, act = self.model.sample(cond, state, text, steps=flow_steps, generator=gens)
        return self.stats.denorm_action(act.float().cpu().numpy())

    def act(self, image: np.ndarray, state: np.ndarray, instruction: str, *, flow_steps: int = 10,
            seed: int = 0) -> np.ndarray:
        """One action chunk [chunk, A], unnormalised, ready for ``env.step``."""
        return self.act_batch(np.asarray(image)[None], np.asarray(state)[None], [instruction],
                              flow_steps=flow_steps, seed=seed)[0]

    @torch.no_grad()
    def predict_video(self, image: np.ndarray, state: np.ndarray, instruction: str, *,
                      flow_steps: int = 10, samples: int = 1, seed: int = 0) -> np.ndarray:
        """Predicted future frames uint8 [future_frames, h, w, 3] at the model resolution
        (frames ``frame_stride``, ``2*frame_stride``, ... dataset frames ahead), the mean of
        ``samples`` generations from independent noise (one batch)."""
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        cond, st, text = self._inputs(np.asarray(image)[None], np.asarray(state)[None], [instruction])
        gen = torch.Generator(device=self.device).manual_seed(int(seed))
        many = [x.expand(samples, *x.shape[1:]) for x in (cond, st, text)]
        video, _ = self.model.sample(*many, steps=flow_steps, generator=gen)
        return to_uint8(self.model.decode_frames(video.float().mean(0, keepdim=True), cond[:1]))[0]

    @torch.no_grad()
    def block_features(self, image: np.ndarray, state: np.ndarray, instruction: str,
                       blocks: list[int], *, future: np.ndarray | None = None, t: float = 1.0,
                       seed: int = 0) -> dict[int, torch.Tensor]:
        """Video tokens of the given blocks: ``{block: [F_video, N, D]}`` (F_video = 1 + future).

        The future frames are ``future`` (uint8 [Ff, H, W, 3], e.g. the true
        frames) noised to flow time ``t``; by default pure noise (``t = 1``).
        """
        names = block_names(self.model)
        bad = [b for b in blocks if not 0 <= b < len(names)]
        if bad:
            raise ValueError(f"blocks {bad} out of range; the model has blocks 0..{len(names) - 1}")
        cond, st, text = self._inputs(np.asarray(image)[None], np.asarray(state)[None], [instruction])
        gen = torch.Generator().manual_seed(int(seed))
        noise = torch.randn((1, *self.model.video_noise_shape), generator=gen).to(self.device)
        if future is not None:
            # encoded together with the current frame: a causal video latent needs it first
            now = self.preprocess(np.asarray(image, dtype=np.uint8))[None, None]
            fut = normalise_frames(torch.from_numpy(self.resize(future)))[None]
            latents = self.model.encode_frames(torch.cat([now, fut], dim=1).to(self.device))
            x = self.model.future_target(cond, latents[:, 1:])
            video = (1 - t) * x + t * noise
        else:
            video = noise
        acts = torch.randn((1, self.action_chunk, self.action_dim), generator=gen).to(self.device)
        caps = [BlockCapture(self.model, names[b], select=self.model.video_tokens) for b in blocks]
        try:
            self.model(cond, video, acts, st, text, torch.full((1,), float(t), device=self.device))
            return {b: c.pop()[0].float().cpu() for b, c in zip(blocks, caps, strict=True)}
        finally:
            for c in caps:
                c.remove()


def load_policy(path: str | Path, device: str = "cpu") -> Policy:
    """A :class:`Policy` from a run directory (its latest checkpoint), a checkpoint file or a
    folder ``wam4d export`` wrote (named by the SHA-256 of its weights file)."""
    if is_exported(path):
        folder = Path(path)
        return Policy(load_exported(folder, device), folder, device,
                      file_sha256(folder / EXPORTED_WEIGHTS))
    ckpt = resolve(path)
    state, sha256 = load_verified(ckpt, map_location=device)
    return Policy(state, ckpt, device, sha256)
