"""Where do a wam_dit policy's action tokens look? Attention per block at Meta-World resets.

    .venv/bin/python benchmarks/policy_attention.py CHECKPOINT TASK [--scenes 8] [--t 0.6]

One forward pass over ``--scenes`` evaluation scenes as reset (seeds 101000+, the scenes
``policy_inputs.py`` uses), the actions and future video at flow time ``--t`` from one noise.
For each block it reports how the action tokens' attention is spread: its entropy over all
tokens (divided by log T: 1 = uniform), the mass on the current frame's patches and the largest
mass on any one of them, on the noisy future frames, on the task and state tokens and on the
action tokens themselves. A policy that reads where an object is has a block whose action tokens
put a large share on one current-frame patch; with uniform attention one patch gets 1/T.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


@contextmanager
def recorded_attention(weights: list[Any]) -> Iterator[None]:
    """Record the attention weights of every scaled_dot_product_attention call inside."""
    import torch
    import torch.nn.functional as F

    plain = F.scaled_dot_product_attention

    def recording(q, k, v, attn_mask=None, **kw):
        scores = q @ k.transpose(-1, -2) / q.shape[-1] ** 0.5
        if attn_mask is not None:
            scores = scores.masked_fill(~attn_mask, float("-inf"))
        weights.append(torch.softmax(scores, dim=-1))
        return plain(q, k, v, attn_mask=attn_mask, **kw)

    F.scaled_dot_product_attention = recording
    try:
        yield
    finally:
        F.scaled_dot_product_attention = plain


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("task")
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--t", type=float, default=0.6, help="flow time of the noisy actions and video")
    args = ap.parse_args()
    import torch
    from policy_inputs import scenes

    from wam4d.envs.metaworld import instruction
    from wam4d.models.policy import load_policy

    policy = load_policy(args.checkpoint)
    model = policy.model
    images, states, _ = scenes(args.task, args.scenes, 0, policy.camera.rsplit(".", 1)[-1],
                               policy.dataset_hw[0])
    cond, state, text = policy._inputs(images, states, [instruction(args.task)] * len(images))
    gen = torch.Generator().manual_seed(0)
    b = cond.shape[0]
    video = torch.randn((b, *model.video_noise_shape), generator=gen)
    actions = torch.randn(b, model.cfg.action_chunk, model.cfg.action_dim, generator=gen)
    weights: list[Any] = []
    with torch.no_grad(), recorded_attention(weights):
        model(cond, video, actions, state, text, torch.full((b,), args.t))
    nf, nv, nc, n = model.n_frame, model.n_video, model.n_cond, model.num_tokens
    rows = []
    for block, w in enumerate(weights):
        a = w[:, :, nv + nc:, :]  # the action tokens' queries: [B, heads, chunk, T]
        rows.append({"block": block,
                     "entropy": float(-(a * a.clamp_min(1e-12).log()).sum(-1).mean() / np.log(n)),
                     "current_frame": float(a[..., :nf].sum(-1).mean()),
                     "max_patch": float(a[..., :nf].max(-1).values.mean()),
                     "future_frames": float(a[..., nf:nv].sum(-1).mean()),
                     "task": float(a[..., nv].mean()), "state": float(a[..., nv + 1].mean()),
                     "actions": float(a[..., nv + nc:].sum(-1).mean())})
    print(f"{'block':>5} {'entropy':>8} {'current':>8} {'max patch':>9} {'future':>7} {'task':>6} "
          f"{'state':>6} {'actions':>7}   (uniform patch: {1 / n:.3f})")
    for r in rows:
        print(f"{r['block']:5d} {r['entropy']:8.3f} {r['current_frame']:8.3f} {r['max_patch']:9.3f} "
              f"{r['future_frames']:7.3f} {r['task']:6.3f} {r['state']:6.3f} {r['actions']:7.3f}")
    print(json.dumps({"checkpoint": args.checkpoint, "task": args.task, "tokens": n, "rows": rows}))


if __name__ == "__main__":
    main()
