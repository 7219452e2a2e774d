"""How the trainer spreads over processes: ``train.parallel`` and activation checkpointing.

``ddp`` (the default) keeps a full model, optimiser and EMA on every process and
averages gradients (the trainer wraps the objective in DDP). ``fsdp`` shards
them instead, with FSDP2 (:func:`torch.distributed.fsdp.fully_shard`): one
group per backbone block (its parameters all-gathered just before the block
runs and freed after it, its gradients reduce-scattered), then the objective
as the root group (the rest of the backbone and the student projector P_h).
The frozen teacher projector P_z is left out of the sharding: it is small,
drawn from its seed identically on every rank, and its hash is checked on
resume as before. The EMA is kept as shards of the same layout and updated
where they live; validation copies it into the live shards and back.

An fsdp run always has a process group (a single process gets a one-rank
group in memory), so its checkpoints have one format at every size: the
sharded state with DCP beside a consolidated ``.pt`` that every loader
(policy, evaluation, cost bench) reads as it reads a ddp checkpoint
(:mod:`wam4d.models.checkpoint`).

Activation checkpointing recomputes each block in the backward pass
(non-reentrant :func:`torch.utils.checkpoint.checkpoint`) *inside* the block's
module call: module hooks (the alignment capture, FSDP's all-gather and
reshard) run once per forward and never while recomputing, and parameter
names do not change (``checkpoint_wrapper`` would rename them and run the
capture hook again in the backward pass).
"""

from __future__ import annotations

import contextlib
import copy
import functools
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from wam4d.configtools import ConfigError
from wam4d.models import checkpoint as ck
from wam4d.models.blocks import block_names
from wam4d.progress import get_logger

log = get_logger("wam4d.train")


def init_process_group(world: int, device: torch.device, parallel: str) -> bool:
    """Create the process group the run needs unless one exists; True when created here.

    ``torchrun`` (``world > 1``) needs one for either layout; a single fsdp process
    gets a one-rank group held in memory (no launcher, no port).
    """
    if dist.is_initialized() or (world == 1 and parallel != "fsdp"):
        return False
    backend = "nccl" if device.type == "cuda" else "gloo"
    if world > 1:
        dist.init_process_group(backend)
    else:
        dist.init_process_group(backend, store=dist.HashStore(), rank=0, world_size=1)
    return True


def share() -> tuple[int, int]:
    """(rank, world) of this process in its job: (0, 1) outside torch.distributed."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def gather(obj: Any) -> list[Any]:
    """Every process's ``obj``, in rank order (the process group's ``all_gather_object``)."""
    parts: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(parts, obj)
    return parts


def blocks_of(model: nn.Module, option: str) -> list[str]:
    """The backbone's block names, or a config error naming ``train.<option>``."""
    return need_blocks(block_names(model), model, option)


def need_blocks(names: list[str], model: nn.Module, option: str) -> list[str]:
    """``names`` (the backbone's blocks), or a config error naming ``train.<option>`` if none."""
    if not names:
        raise ConfigError(f"train.{option}: cannot find the blocks of {type(model).__name__} "
                          "(no block_names(), blocks, transformer_blocks or layers); give the "
                          f"backbone a block_names() method, or leave train.{option} at its default")
    return names


def _recomputed(forward: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(forward)
    def run(*args: Any, **kwargs: Any) -> Any:
        if not torch.is_grad_enabled():  # evaluation: nothing is kept for a backward pass
            return forward(*args, **kwargs)
        return torch.utils.checkpoint.checkpoint(forward, *args, use_reentrant=False, **kwargs)
    return run


def checkpoint_blocks(model: nn.Module) -> list[str]:
    """Recompute every block's activations in the backward pass (see the module docstring);
    returns the block names. Bit-identical results: the recomputation is the same arithmetic."""
    return recompute_blocks(model, blocks_of(model, "activation_checkpointing"))


def recompute_blocks(model: nn.Module, names: list[str]) -> list[str]:
    """:func:`checkpoint_blocks` of the blocks ``names``."""
    for name in need_blocks(names, model, "activation_checkpointing"):
        block = model.get_submodule(name)
        block.forward = _recomputed(block.forward)
    return names


def full_state(state: dict[str, Any]) -> dict[str, torch.Tensor]:
    """``state`` with every sharded tensor gathered: on CPU on rank 0, empty on the others.

    A collective: every rank calls it with the same keys (one tensor gathered at a time).
    """
    from torch.distributed.tensor import DTensor

    rank = dist.get_rank()
    out = {}
    for key, value in state.items():
        full = value.full_tensor() if isinstance(value, DTensor) else value
        if rank == 0:
            out[key] = full.detach().cpu()
    return out


def as_float(value: torch.Tensor) -> float:
    """A scalar that may be a DTensor (the gradient norm over sharded gradients)."""
    return float(value.full_tensor() if hasattr(value, "full_tensor") else value)


def setup(cfg: Any, objective: nn.Module, device: torch.device,
          blocks: list[str]) -> tuple[nn.Module | None, Sharded | None]:
    """The ddp EMA copy, or the sharded objective with its EMA (fsdp); activation checkpointing.

    ``objective.model`` is the backbone, ``blocks`` its block names. The ddp EMA is copied
    before the blocks are wrapped for recomputation (it only runs without gradients).
    """
    model = objective.model
    ema = sharded = None
    if cfg.parallel == "fsdp":
        if cfg.activation_checkpointing:
            recompute_blocks(model, blocks)
        sharded = Sharded(objective, model, device, cfg.ema > 0, blocks)
        if objective.aligner is not None and dist.get_rank() == 0:
            log.warning("train.parallel: fsdp does not measure the gradient-norm ratio (grad/* "
                        "metrics): its extra backward passes would run FSDP's gradient hooks "
                        "out of turn; measure it with train.parallel: ddp")
    else:
        ema = copy.deepcopy(model).requires_grad_(False) if cfg.ema > 0 else None
        if cfg.activation_checkpointing:
            recompute_blocks(model, blocks)
    return ema, sharded


@torch.no_grad()
def update_ema(ema: nn.Module | None, sharded: Sharded | None, model: nn.Module, rate: float,
               step: int) -> None:
    """One EMA update after optimiser step ``step``, where the EMA lives (the ddp copy ``ema`` of
    ``model``, or the shards): ``ema <- decay * ema + (1 - decay) * weights`` with
    ``decay = min(rate, (1 + step) / (10 + step))``; nothing for ``rate <= 0`` (no EMA)."""
    if rate <= 0:
        return
    decay = min(rate, (1 + step) / (10 + step))
    if sharded is not None:
        sharded.update_ema(decay)
        return
    for e, p in zip(ema.parameters(), model.parameters(), strict=True):
        e.lerp_(p.detach(), 1 - decay)


@contextlib.contextmanager
def ema_objective(objective: nn.Module, net: nn.Module, ema: nn.Module | None,
                  sharded: Sharded | None) -> Iterator[nn.Module]:
    """Inside: the objective that validation runs, with the EMA weights (the live ones without an
    EMA): the sharded objective ``net`` with the EMA in its shards, or ``objective``'s parts
    around the ddp copy ``ema`` (its block capture removed after)."""
    if sharded is not None:
        with sharded.ema_weights():
            yield net
        return
    from wam4d.train.step import Objective

    obj = Objective(ema if ema is not None else objective.model, objective.aligner, objective.block,
                    objective.weights, objective.teacher_grid)
    try:
        yield obj
    finally:
        if obj.capture is not None:
            obj.capture.remove()


class Sharded:
    """The objective under FSDP2, its sharded EMA, and their checkpoints (train.parallel: fsdp)."""

    def __init__(self, objective: nn.Module, model: nn.Module, device: torch.device, ema: bool,
                 blocks: list[str]):
        from torch.distributed.device_mesh import init_device_mesh
        from torch.distributed.fsdp import fully_shard

        mesh = init_device_mesh(device.type, (dist.get_world_size(),))
        for name in need_blocks(blocks, model, "parallel"):
            fully_shard(model.get_submodule(name), mesh=mesh)
        self.aligner = getattr(objective, "aligner", None)
        frozen = set(self.aligner.p_z.parameters()) if self.aligner is not None else set()
        fully_shard(objective, mesh=mesh, ignored_params=frozen or None)
        self.net, self.model = objective, model
        self.names = [name for name, _ in model.named_parameters()]
        self.ema = [p.detach().clone() for p in model.parameters()] if ema else None

    @torch.no_grad()
    def update_ema(self, decay: float) -> None:
        """``ema <- decay * ema + (1 - decay) * weights``, shard by shard (as the ddp EMA)."""
        if self.ema is None:
            return
        for e, p in zip(self.ema, self.model.parameters(), strict=True):
            e.lerp_(p.detach(), 1 - decay)

    @contextlib.contextmanager
    def ema_weights(self) -> Iterator[None]:
        """Inside: the live shards hold the EMA weights (if any); after: the trained ones again.

        The root keeps its gathered parameters after a forward pass; they are freed on
        both sides so that the next forward gathers the shards as they are now.
        """
        self.net.reshard()
        params = list(self.model.parameters()) if self.ema is not None else []
        live = [p.detach().clone() for p in params]
        with torch.no_grad():
            for p, e in zip(params, self.ema or [], strict=True):
                p.copy_(e)
        try:
            yield
        finally:
            self.net.reshard()
            with torch.no_grad():
                for p, w in zip(params, live, strict=True):
                    p.copy_(w)

    def _ema_state(self) -> dict[str, torch.Tensor]:
        """The EMA as a state dict of the model (its buffers are the model's)."""
        shadow = dict(zip(self.names, self.ema or [], strict=False))
        return {k: shadow.get(k, v) for k, v in self.model.state_dict().items()}

    def state_template(self, opt: torch.optim.Optimizer) -> dict[str, Any]:
        """This rank's model, optimiser and EMA state as DCP saves it and loads into it."""
        from torch.distributed.checkpoint.state_dict import get_state_dict

        model, optim = get_state_dict(self.net, opt)
        state = {"model": model, "optim": optim}
        if self.ema is not None:
            state["ema"] = dict(zip(self.names, self.ema, strict=True))
        return state

    def save(self, run_dir: Path, step: int, opt: torch.optim.Optimizer, extra: dict[str, Any],
             keep: int) -> Path | None:
        """Every rank: the sharded state with DCP, then (rank 0) the consolidated ``.pt``:
        ``extra`` plus full model, EMA and aligner weights, no optimiser."""
        hashes = ck.save_sharded(run_dir, step, self.state_template(opt))
        weights = {"model": full_state(self.model.state_dict()),
                   "ema": full_state(self._ema_state()) if self.ema is not None else None,
                   "aligner": (full_state(self.aligner.state_dict())
                               if self.aligner is not None else None)}
        if dist.get_rank() != 0:
            return None
        where = ck.sharded_path(ck.checkpoint_path(run_dir, step)).name
        state = {**extra, **weights, "optimizer": None,
                 "sharded": {"dir": where, "sha256": hashes, "world": dist.get_world_size()}}
        return ck.save_checkpoint(run_dir, step, state, keep)

__all__ = ["Sharded", "as_float", "blocks_of", "checkpoint_blocks", "full_state", "ema_objective",
           "gather", "init_process_group", "need_blocks", "recompute_blocks", "setup", "share",
           "update_ema"]
