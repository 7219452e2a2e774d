"""``gpu_check``'s ``wan_step`` part: a Wan-layout training step at the largest depth that fits.

The transformer is Wan2.2-TI2V-5B's (3072 wide: 24 heads x 128, FFN 14336, text width 4096,
patch 1 x 2 x 2, 48 latent channels) and the VAE its residual Wan2.2 VAE (base width 160,
48 channels, 16x space, 4x time), both randomly initialised (the cost does not depend on
the weights). Its depth is the largest of ``depths`` whose estimated training memory (fp32
weights, gradients and AdamW moments of the trainable parameters, the frozen VAE, a margin
for the recomputed activations) fits the device's free memory; a step that still runs out
of memory steps down to the next depth. The run is ``wam4d train``'s own step on synthetic
episodes (:mod:`wam4d.train.synthetic`) in cached mode, bf16 autocast, activation
checkpointing, alignment at floor(2/3 depth) (block 20 of 30) with the official projector
widths. Reported: depth and parameters, step time, peak memory, and the VAE's share of a
step (one batch encoded alone: what ``store.latents`` saves per step).

Where diffusers is not installed (it is an optional package on the GPU machine) the part is
skipped with that reason; the other parts still run.
"""

from __future__ import annotations

import importlib.util
import math
import statistics
import tempfile
import time
from collections.abc import Callable
from typing import Any

from gpu_check_run import SkipPart, all_finite, free_memory, peak_memory_mib, sync, torch_mod

WAN22_TRANSFORMER = {"patch_size": [1, 2, 2], "num_attention_heads": 24, "attention_head_dim": 128,
                     "text_dim": 4096, "freq_dim": 256, "ffn_dim": 14336, "num_layers": 30,
                     "cross_attn_norm": True, "qk_norm": "rms_norm_across_heads", "eps": 1e-6,
                     "rope_max_seq_len": 1024}
WAN22_VAE = {"base_dim": 160, "decoder_base_dim": 256, "z_dim": 48, "dim_mult": [1, 2, 4, 4],
             "num_res_blocks": 2, "temperal_downsample": [False, True, True], "is_residual": True,
             "in_channels": 12, "out_channels": 12, "patch_size": 2, "scale_factor_spatial": 16}
TRAIN = {"backbone": "wan", "preset": "default", "image_size": 256, "patch": 32, "future_frames": 8,
         "frame_stride": 2, "action_chunk": 16, "batch_size": 4, "precision": "bf16", "ema": 0.0,
         "activation_checkpointing": True, "video_target": "frame", "video_prediction": "velocity",
         "latent_loss": "velocity",
         "align": {"proj_dim": 2048, "student_hidden": 2048, "teacher_hidden": 3072,
                   "lambda_motion": 0.005, "lambda_dest": 0.01, "variant": "official_fastwam"}}
GPU_WAN = {"transformer": WAN22_TRANSFORMER, "vae": WAN22_VAE, "depths": [30, 24, 20, 16, 12, 8, 4],
           "train": TRAIN, "data": {"episodes": 2, "length": 24, "clip_frames": 24,
                                    "frame_hw": (256, 256)},
           "margin_gib": 6.0, "steps": 3}
DRY_WAN = {"transformer": {"num_attention_heads": 2, "attention_head_dim": 12, "text_dim": 32,
                           "freq_dim": 32, "ffn_dim": 48, "patch_size": [1, 1, 1]},
           "vae": {"base_dim": 8, "z_dim": 8, "dim_mult": [1, 1, 1, 1], "num_res_blocks": 1},
           "depths": [3, 2], "train": {**TRAIN, "image_size": 64, "patch": 16, "future_frames": 4,
                                       "frame_stride": 1, "action_chunk": 4, "batch_size": 2,
                                       "align": {**TRAIN["align"], "proj_dim": 16,
                                                 "student_hidden": 16, "teacher_hidden": 16}},
           "data": {"episodes": 2, "length": 8, "clip_frames": 8, "frame_hw": (64, 64)},
           "margin_gib": 0.0, "steps": 2}
TEACHER = {"patch": 16, "dim": 1024}  # a Trace Anything-shaped target: 16 px tokens, 1024-d


def choose_depth(depths: list[int], need_gib: Callable[[int], float], free_gib: float) -> list[int]:
    """The depths to try, largest first, starting at the largest estimated to fit ``free_gib``
    (the smallest one when none is estimated to fit: the step itself then decides)."""
    ordered = sorted(depths, reverse=True)
    fits = [d for d in ordered if need_gib(d) <= free_gib]
    return ordered[ordered.index(fits[0]):] if fits else ordered[-1:]


def estimate(wan: dict[str, Any]) -> tuple[Callable[[int], float], dict[str, float]]:
    """GiB of training state by depth, from a 0- and a 1-block transformer and the VAE."""
    from diffusers import AutoencoderKLWan, WanTransformer3DModel

    def count(module: Any) -> int:
        return sum(p.numel() for p in module.parameters())

    t_cfg = {**wan["transformer"], "in_channels": wan["vae"]["z_dim"], "out_channels": wan["vae"]["z_dim"]}
    base = count(WanTransformer3DModel(**{**t_cfg, "num_layers": 0}))
    block = count(WanTransformer3DModel(**{**t_cfg, "num_layers": 1})) - base
    vae = count(AutoencoderKLWan(**wan["vae"]))
    gib = 2.0 ** 30
    counts = {"transformer_base_M": base / 1e6, "block_M": block / 1e6, "vae_M": vae / 1e6}
    return (lambda depth: (16 * (base + depth * block) + 4 * vae) / gib + wan["margin_gib"]), counts


def free_gib(device: str) -> float:
    """Free device memory (CUDA), or the host's available memory (``MemAvailable``)."""
    torch = torch_mod()
    if device.startswith("cuda"):
        return torch.cuda.mem_get_info()[0] / 2.0 ** 30
    with open("/proc/meminfo") as fh:
        kib = next(int(line.split()[1]) for line in fh if line.startswith("MemAvailable:"))
    return kib / 2.0 ** 20


def one_depth(m: Any, sizes: Any, wan: dict[str, Any], depth: int, train_config: Callable,
              tmp: str) -> dict[str, Any]:
    """Build the run at ``depth`` and time its steps and one batch's VAE encoding."""
    torch = torch_mod()
    args = {"init": "random", "transformer": {**wan["transformer"], "num_layers": depth},
            "vae": wan["vae"]}
    cfg = train_config(m, sizes, {**wan["train"], "backbone_args": args}, "cached", f"{tmp}/d{depth}")
    t0 = time.perf_counter()
    parts = m.synthetic.synthetic_run(cfg, m.synthetic.SyntheticData(**wan["data"]), "random", TEACHER)
    trainer = m.trainer.Trainer(cfg, overwrite=True, parts=parts)
    build_s = time.perf_counter() - t0
    model = trainer.model
    batch = m.data.collate([trainer.train_set[i] for i in range(cfg.batch_size)])
    frames = m.inputs.normalise_frames(batch["frames"]).to(trainer.device)
    encode = []
    for _ in range(2):
        sync()
        t = time.perf_counter()
        with torch.no_grad(), trainer.autocast:
            model.encode_frames(frames)
        sync()
        encode.append(time.perf_counter() - t)
    steps = [trainer.step() for _ in range(wan["steps"])]
    step_s = statistics.median(s["time/step_s"] for s in steps[1:] or steps)
    peak, kind = peak_memory_mib()
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    row = {"depth": depth, "aligned_block": trainer.objective.block, "width": model.cfg.width,
           "trainable_B": trainable / 1e9,
           "frozen_vae_M": sum(p.numel() for p in model.latent.parameters()) / 1e6,
           "video_tokens": model.cfg.latent_frames * model.n_tokens, "batch": cfg.batch_size,
           "autocast": str(getattr(trainer.autocast, "fast_dtype", "off")), "build_s": build_s,
           "step_s": step_s, "first_step_s": steps[0]["time/step_s"], "vae_encode_s": encode[-1],
           "vae_share_of_step": encode[-1] / step_s, "peak_memory_mib": peak, "memory": kind,
           **{k: v for k, v in steps[-1].items() if k.startswith("loss/")},
           "grad_norm": steps[-1]["grad_norm"]}
    row["checks"] = {
        "losses finite": all(math.isfinite(v) for s in steps for k, v in s.items()
                             if k.startswith("loss/")),
        "gradient norms finite": all(math.isfinite(s["grad_norm"]) and s["grad_norm"] > 0
                                     for s in steps),
        "parameters finite": all_finite(trainer.objective.parameters()),
        "bf16 autocast": "bfloat16" in row["autocast"],
    }
    del trainer, parts, model
    return row


def part_wan_step(sizes: Any, deadline: float, need: Callable[[str], Any],
                  train_config: Callable) -> dict[str, Any]:
    """See the module docstring."""
    if importlib.util.find_spec("diffusers") is None:
        raise SkipPart("diffusers is not installed here: the Wan-layout step needs its "
                       "WanTransformer3DModel and AutoencoderKLWan (pip install diffusers)")
    torch = torch_mod()
    m = need("wan_step")
    wan = sizes.wan
    need_gib, counts = estimate(wan)
    free = free_gib(sizes.device)
    order = choose_depth(wan["depths"], need_gib, 0.9 * free)
    out: dict[str, Any] = {"free_gib": free, **counts,
                           "estimate_gib": {str(d): need_gib(d) for d in wan["depths"]},
                           "tried": [], "failed_checks": []}
    with tempfile.TemporaryDirectory() as tmp:
        for depth in order:
            if out["tried"] and time.monotonic() > deadline:
                out["tried"].append({"depth": depth, "outcome": "not tried: the time budget ran out"})
                break
            free_memory()
            try:
                row = one_depth(m, sizes, wan, depth, train_config, tmp)
            except torch.cuda.OutOfMemoryError as err:
                out["tried"].append({"depth": depth, "outcome": f"out of memory ({str(err)[:160]})"})
                free_memory()
                continue
            out["tried"].append({"depth": depth, "outcome": "ran"})
            out["step"] = row
            out["failed_checks"] = [k for k, ok in row["checks"].items() if not ok]
            break
    if "step" not in out:
        out["failed_checks"].append(f"no depth of {order} ran")
    return out


def markdown(result: dict[str, Any], num: Callable[..., str]) -> list[str]:
    """The report's section of the part."""
    lines = ["", "## wan_step (Wan2.2-TI2V-5B layout, random init, bf16, activation checkpointing)",
             "", f"Free memory {num(result['free_gib'], '.1f')} GiB; one block "
             f"{num(result['block_M'], '.1f')} M parameters, VAE {num(result['vae_M'], '.1f')} M; "
             "tried: " + "; ".join(f"{t['depth']} blocks: {t['outcome']}" for t in result["tried"]) + "."]
    r = result.get("step")
    if r:
        lines += ["", "| blocks | aligned | trainable (B) | tokens | batch | step (s) | VAE encode (s) | "
                  "VAE share | peak memory (MiB) | loss/total |", "|---|---|---|---|---|---|---|---|---|---|",
                  f"| {r['depth']} | {r['aligned_block']} | {num(r['trainable_B'], '.3g')} | "
                  f"{r['video_tokens']} | {r['batch']} | {num(r['step_s'], '.3f')} | "
                  f"{num(r['vae_encode_s'], '.3f')} | {num(r['vae_share_of_step'], '.1%')} | "
                  f"{num(r['peak_memory_mib'], '.0f')} | {num(r.get('loss/total'))} |"]
    return lines
