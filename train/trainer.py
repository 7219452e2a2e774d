"""``wam4d train``: one trainer for baseline, cached and online alignment.

A plain run needs no launcher; under ``torchrun`` it runs DDP (gloo on CPU,
nccl on GPU) or, with ``train.parallel: fsdp``, shards the model with FSDP2
(:mod:`wam4d.train.parallel`). Rank 0 writes the run directory: resolved config,
metrics JSONL, TensorBoard events and atomic checkpoints. Resuming restores model,
EMA, aligner (P_z included), optimiser, scheduler, RNG and the sampler
position, so N straight steps equal N/2 + resume + N/2 exactly on CPU.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

from wam4d import writer_lock
from wam4d.config import StoreConfig, TrainConfig
from wam4d.configtools import to_dict
from wam4d.errors import Wam4dError
from wam4d.models import checkpoint as ck
from wam4d.outputs import claim_output, has_content, prepare_output
from wam4d.progress import bar, get_logger
from wam4d.provenance import write_resolved_config
from wam4d.threads import usable_cores, wait_policy_warning
from wam4d.train import parallel
from wam4d.train.augment import drop_state, random_shift
from wam4d.train.build import RunParts, build_run
from wam4d.train.data import WindowDataset, WindowSampler, collate, worker_init
from wam4d.train.logs import interrupts_deferred, mean_metrics, peak_memory_mb
from wam4d.train.optim import lr_factor, optimiser
from wam4d.train.resume import ThisRun, restore
from wam4d.train.step import (
    CachedTargets,
    NoTargets,
    draw_noise,
    gradient_norms,
    noise_seed,
    to_device,
    validation_losses,
)

log = get_logger("wam4d.train")


class Trainer:
    """One run: ``step()`` is the single optimisation step of every mode; ``fit()`` loops."""

    def __init__(self, cfg: TrainConfig, *, resume: bool = False, overwrite: bool = False,
                 parts: RunParts | None = None, store: StoreConfig | None = None):
        self.cfg = cfg
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.device = self._device()
        self.autocast = self._autocast()
        inputs = self._inputs()
        self.owns_group = parallel.init_process_group(self.world, self.device, cfg.parallel)
        # float32 sums split over another thread count round differently on some CPUs: a run
        # continues bit for bit only on the threads it had (recorded in every checkpoint)
        self.threads = cfg.threads or max(1, usable_cores() // self.world)
        torch.set_num_threads(self.threads)
        if (why := wait_policy_warning()) and self.rank == 0:
            log.warning("%s", why)
        self.run_dir = Path(cfg.output)
        # train.output checked before anything is written, and held (wam4d/outputs.py)
        resuming = prepare_output(cfg.output, "train.output", "train", inputs,
                                  [cfg.dataset, cfg.cache], resume=resume, overwrite=overwrite,
                                  writer=self.rank == 0, barrier=self._barrier)
        self.config = to_dict(cfg)  # what every checkpoint records and --resume compares
        torch.manual_seed(cfg.seed)
        self.parts = parts or build_run(cfg)
        p = self.parts
        self.model = p.model.to(self.device)
        self.objective = p.objective.to(self.device)
        store = store or StoreConfig()
        self.latents = None
        if store.latents:  # encoded once, before fsdp shards the encoder
            from wam4d.train.latents import default_root, prepare_latents

            root = store.latents_dir or default_root(cfg.cache, cfg.output)
            digest = p.meta["dataset"]["identity"]["digest"]  # verified by build_run
            self.latents = prepare_latents(self.model, p.info, digest, p.arrays, p.spec, p.hw,
                                           p.starts, root, self.device)
            p.meta["latents"] = self.latents.record()
        self.ema, self.sharded = parallel.setup(cfg, self.objective, self.device, p.blocks)
        self.online = None  # the teacher run in the step (online mode)
        if cfg.mode == "online":
            from wam4d.train.online import OnlineTargets

            self.online = OnlineTargets.from_parts(p, self.device)
        # where the step's teacher tokens come from, chosen once: none, the cache or the teacher
        self.targets = (self.online if self.online is not None
                        else CachedTargets() if cfg.mode == "cached" else NoTargets())
        self.trainable = [x for x in self.objective.parameters() if x.requires_grad]
        self.opt, self.sched = optimiser(self.trainable, cfg)
        self.net = (torch.nn.parallel.DistributedDataParallel(self.objective)
                    if self.world > 1 and self.sharded is None else self.objective)
        # what the step calls: ``net``, compiled with train.compile (validation stays eager)
        self.forward = self.net
        if cfg.compile:
            import torch._functorch.config as functorch_config

            # the gradient-ratio probe differentiates the losses once more (retain_graph), which a
            # compiled backward that donates its buffers refuses
            functorch_config.donated_buffer = False
            self.forward = torch.compile(self.net)
        self.step_idx = 0
        self.metrics_path = self.run_dir / "metrics.jsonl"
        if resuming:  # continue from the run's newest checkpoint, if it has one (train/resume.py)
            now = ThisRun(self.config, p.meta, self.model.cfg.target_scale, self.threads,
                          cfg.dataset)
            self.step_idx = restore(self.run_dir, now, self.model, self.ema, self.objective.aligner,
                                    self.opt, self.sched, self.sharded, self.device)
            if self.rank == 0:  # the lines past the checkpoint are logged again
                ck.trim_metrics(self.metrics_path, self.step_idx)
        self.sampler = WindowSampler(len(p.train_windows), cfg.batch_size, cfg.seed, self.rank,
                                     self.world, start=self.step_idx * cfg.grad_accum)
        reader = p.cache.reader() if cfg.mode == "cached" else None
        self.train_set = WindowDataset(p.arrays, p.train_windows, p.spec, p.stats, p.text, reader,
                                       p.view, p.feature, self.latents)
        self.val_set = WindowDataset(p.arrays, p.val_windows, p.spec, p.stats, p.text, reader,
                                     p.view, p.feature, self.latents)
        self.loader = torch.utils.data.DataLoader(
            self.train_set, batch_sampler=self.sampler, num_workers=cfg.num_workers,
            collate_fn=collate, worker_init_fn=worker_init, prefetch_factor=4 if cfg.num_workers else None,
            persistent_workers=False)
        self.val_loader = torch.utils.data.DataLoader(self.val_set, batch_size=cfg.batch_size,
                                                      collate_fn=collate, shuffle=False)
        self._iter = None
        self._mean_frame = torch.from_numpy(p.mean_frame)
        self._ratio_params = p.aligned_params if self.sharded is None else []  # not under fsdp: setup()
        self._tb = None

    # ------------------------------------------------------------ setup
    def _device(self) -> torch.device:
        want = self.cfg.device
        if want == "auto":
            want = "cuda" if torch.cuda.is_available() else "cpu"
        if want.startswith("cuda"):
            if not torch.cuda.is_available():
                raise Wam4dError("train.device: cuda requested but no GPU is visible; use cpu")
            local = int(os.environ.get("LOCAL_RANK", "0"))
            torch.cuda.set_device(local)
            return torch.device("cuda", local)
        return torch.device(want)

    def _autocast(self) -> contextlib.AbstractContextManager:
        prec = self.cfg.precision
        if prec == "auto":
            prec = "bf16" if self.device.type == "cuda" else "fp32"
        if prec == "bf16":
            if self.device.type == "cpu" and not cpu_has_bf16() and self.rank == 0:
                log.warning("train.precision=bf16 on a CPU without bf16 instructions (avx512_bf16, "
                            "AMX): its products are emulated, slower than fp32's; use "
                            "--train.precision=fp32 here")
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _inputs(self) -> dict[str, str]:
        """What the run reads, by config field: its output must lie apart from each."""
        c = self.cfg
        return {"train.dataset": c.dataset, **({"train.cache": c.cache} if c.mode != "baseline" else {}),
                **({"train.teacher_weights": c.teacher_weights} if c.mode == "online" else {})}

    def _barrier(self) -> None:
        if self.world > 1 and dist.is_initialized():
            dist.barrier()

    # ------------------------------------------------------------ checkpoint
    def _run_state(self) -> dict[str, Any]:
        """What a checkpoint holds besides weights and optimiser (the same on every rank)."""
        return {"step": self.step_idx, "scheduler": self.sched.state_dict(), "rng": ck.rng_state(),
                "config": self.config, "meta": self.parts.meta,
                "mean_frame": self._mean_frame, "threads": self.threads, "format": ck.FORMAT}

    def state(self) -> dict[str, Any]:
        return {**self._run_state(), "model": self.model.state_dict(),
                "ema": self.ema.state_dict() if self.ema is not None else None,
                "aligner": (self.objective.aligner.state_dict()
                            if self.objective.aligner is not None else None),
                "optimizer": self.opt.state_dict()}

    def save(self) -> Path | None:
        path = None
        if self.sharded is not None:  # every rank writes its shards
            state = self._run_state()
            path = self.sharded.save(self.run_dir, self.step_idx, self.opt, state, self.cfg.keep_last)
        elif self.rank == 0:
            state = self.state()
            path = ck.save_checkpoint(self.run_dir, self.step_idx, state, self.cfg.keep_last)
        self._barrier()
        return path

    # ------------------------------------------------------------ the step
    def _next_batch(self) -> dict[str, torch.Tensor]:
        if self._iter is None:
            self._iter = iter(self.loader)
        return next(self._iter)

    def step(self) -> dict[str, float]:
        """One optimisation step (grad_accum micro-batches); returns its metrics."""
        cfg = self.cfg
        t0 = time.perf_counter()
        wait = targets_s = ratio_s = 0.0
        calls = 0
        sums: dict[str, float] = {}
        ratio: dict[str, float] = {}
        self.objective.train()
        for micro in range(cfg.grad_accum):
            w0 = time.perf_counter()
            batch = to_device(self._next_batch(), self.device)
            wait += time.perf_counter() - w0
            # the micro-batch's seeds: 0 the noise, 1 the random shift, 2 the state dropout
            seeds = [noise_seed(cfg.seed, self.step_idx, micro, self.rank, stream=k) for k in range(3)]
            noise = draw_noise(self.model, batch["frames"].shape[0], seeds[0], self.device,
                               cfg.time_shift, cfg.action_time == "independent")
            if cfg.state_dropout:
                batch = drop_state(batch, cfg.state_dropout, torch.Generator().manual_seed(seeds[2]))
            if cfg.augment_shift:
                batch = random_shift(batch, cfg.augment_shift, torch.Generator().manual_seed(seeds[1]),
                                     self.objective.teacher_grid)
            w1 = time.perf_counter()
            z, n = self.targets.targets(batch)
            targets_s += time.perf_counter() - w1
            calls += n
            # fsdp reduce-scatters every micro-batch: skipping it would keep full gradients
            sync = (self.net.no_sync() if self.net is not self.objective
                    and micro < cfg.grad_accum - 1 else contextlib.nullcontext())
            with sync:
                with self.autocast:
                    losses = self.forward(batch, noise, z)
                self._check_finite(losses, batch)
                if micro == 0 and self._ratio_params and (self.step_idx + 1) % (
                        cfg.grad_ratio_every or cfg.log_every) == 0:
                    w2 = time.perf_counter()
                    ratio = gradient_norms(losses, self.objective.weights, self._ratio_params)
                    ratio_s = time.perf_counter() - w2
                (losses["total"] / cfg.grad_accum).backward()
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach()) / cfg.grad_accum
        clip = cfg.grad_clip if cfg.grad_clip > 0 else float("inf")
        gnorm = parallel.as_float(torch.nn.utils.clip_grad_norm_(self.trainable, clip))
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)
        lr = self.sched.get_last_lr()[0]
        self.sched.step()
        parallel.update_ema(self.ema, self.sharded, self.model, cfg.ema, self.step_idx)
        self.step_idx += 1
        dt = time.perf_counter() - t0 - ratio_s  # a measurement, not part of training's cost
        out = {(f"align/{k}" if k == "motion_moving" else f"loss/{k}"): v for k, v in sums.items()}
        out.update(ratio)
        out.update({"lr": lr, "grad_norm": gnorm, "time/step_s": dt, "time/data_wait_s": wait,
                    "time/targets_s": targets_s,
                    "samples_per_s": cfg.batch_size * cfg.grad_accum * self.world / dt,
                    "teacher_calls": calls, "memory/peak_mb": peak_memory_mb(self.device)})
        return out

    def _check_finite(self, losses: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> None:
        bad = [k for k, v in losses.items() if not torch.isfinite(v.detach()).all()]
        flag = torch.tensor([float(bool(bad))], device=self.device)
        if self.world > 1:
            dist.all_reduce(flag)
        if flag.item() > 0:
            eps = sorted(set(batch["episode"].tolist()))
            raise Wam4dError(f"step {self.step_idx}: non-finite loss "
                             f"({', '.join(bad) or 'on another rank'}; episodes {eps[:8]}); lower "
                             f"train.lr (now {self.cfg.lr}) or check the data of those episodes")

    # ------------------------------------------------------------ the loop
    def fit(self, until: int | None = None) -> dict[str, float]:
        """Train to ``train.steps`` (or stop at step ``until``, checkpointing there)."""
        cfg = self.cfg
        stop = min(cfg.steps, until if until is not None else cfg.steps)
        if self.rank == 0:
            writer_lock.hold(self.run_dir, "train.output")  # (again, when --overwrite made it anew)
            if not has_content(self.run_dir):
                claim_output(self.run_dir, "train")
            write_resolved_config(self.run_dir, "train", cfg, extra={"run": self.parts.meta})
        last: dict[str, float] = {}
        pbar = bar(total=cfg.steps, initial=self.step_idx, desc=f"train ({cfg.mode})", unit="step")
        window: list[dict[str, float]] = []
        saved = self.step_idx
        try:
            while self.step_idx < stop:
                m = self.step()
                window.append(m)
                pbar.update(1)
                pbar.set_postfix(loss=f"{m['loss/total']:.4f}")
                s = self.step_idx
                val_due = s % cfg.val_every == 0 or s == cfg.steps
                if s % cfg.log_every == 0 or s == cfg.steps or val_due:
                    last = mean_metrics(window)  # a validation step also closes the window
                    window = []
                    if val_due and len(self.val_set):  # the EMA (else live) weights, fixed noise
                        with parallel.ema_objective(self.objective, self.net, self.ema,
                                                    self.sharded) as obj:
                            last.update(validation_losses(obj, self.val_loader, self.targets,
                                                          self.model, cfg.seed, cfg.time_shift,
                                                          self.device, self.autocast))
                    self._log(s, last)
                if s % cfg.ckpt_every == 0 or s == stop:
                    self.save()
                    saved = s
        except KeyboardInterrupt:
            if self.world == 1 and self.rank == 0 and self.step_idx > saved:
                log.info("interrupted at step %d: writing a checkpoint", self.step_idx)
                self.save()
            raise
        finally:
            pbar.close()
            if self._tb is not None:
                with interrupts_deferred():
                    self._tb.close()
                self._tb = None
        return last

    def _log(self, step: int, metrics: dict[str, float]) -> None:
        if self.rank != 0:
            return
        with interrupts_deferred():
            self._write_metrics(step, metrics)

    def _write_metrics(self, step: int, metrics: dict[str, float]) -> None:
        with open(self.metrics_path, "a") as fh:
            fh.write(json.dumps({"step": step, **metrics}) + "\n")
        if self._tb is None:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(self.run_dir / "tb"), purge_step=step)
        for k, v in metrics.items():
            self._tb.add_scalar(k, v, step)
        self._tb.flush()


def cpu_has_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 natively (AVX512-BF16 or AMX), as PyTorch sees it."""
    cpu = getattr(torch._C, "_cpu", None)
    probes = [getattr(cpu, n, None) for n in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    return any(bool(p()) for p in probes if p is not None)


def train(cfg: TrainConfig, *, store: StoreConfig | None = None, resume: bool = False,
          overwrite: bool = False) -> dict[str, float]:
    """Run (or continue) the training described by ``cfg`` (``store``: the latent cache, with
    ``store.latents``); returns the last logged metrics."""
    from wam4d.train.checks import curve_warnings, read_metrics, split_warnings

    if cfg.trainer == "lerobot":  # LeRobot's Diffusion Policy as an anchor (lerobot_anchor.py)
        from wam4d.train.lerobot_anchor import train_lerobot

        return train_lerobot(cfg, resume=resume, overwrite=overwrite)
    trainer = Trainer(cfg, resume=resume, overwrite=overwrite, store=store)
    for warning in split_warnings(trainer.parts.meta, cfg.val_fraction) if trainer.rank == 0 else ():
        log.warning(warning)
    try:
        last = trainer.fit()
        for warning in curve_warnings(read_metrics(trainer.metrics_path)) if trainer.rank == 0 else ():
            log.warning(warning)
        return last
    finally:
        if trainer.owns_group and dist.is_initialized():
            dist.destroy_process_group()


__all__ = ["Trainer", "lr_factor", "train"]
