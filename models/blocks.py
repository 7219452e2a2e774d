"""The blocks of a backbone: their names, the default aligned block, and a forward hook that
keeps one block's output.

Model-agnostic: a backbone names its blocks with ``block_names()`` or holds them in a
``blocks`` / ``transformer_blocks`` / ``layers`` list. :class:`BlockCapture` keeps the
output *without detaching*, so a loss on it trains the blocks up to the captured one
(the alignment of the train stage), and the policy reads block features with it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from wam4d.configtools import ConfigError


def block_names(model: nn.Module) -> list[str]:
    """Names of the transformer blocks of ``model`` (``get_submodule`` paths)."""
    names = getattr(model, "block_names", None)
    if callable(names):
        return list(names())
    for attr in ("blocks", "transformer_blocks", "layers"):
        seq = getattr(model, attr, None)
        if isinstance(seq, nn.ModuleList):
            return [f"{attr}.{i}" for i in range(len(seq))]
    return []


def default_layer(depth: int) -> int:
    """floor(2/3 * depth), 0-based (20 for 30 blocks)."""
    return (2 * depth) // 3


def resolve_block(model: nn.Module, layer: int = -1, block: str = "") -> str:
    """The block name to capture: an explicit ``block`` name, else index ``layer``.

    ``layer = -1`` means :func:`default_layer`. An unknown name or an index out
    of range fails now, listing the valid ones.
    """
    names = block_names(model)
    if block:
        try:
            model.get_submodule(block)
        except AttributeError:
            raise ConfigError(f"train.align.block: {block!r} is not a module of "
                              f"{type(model).__name__}; blocks are: {', '.join(names) or '(none found)'}"
                              ) from None
        return block
    if not names:
        raise ConfigError(f"train.align: cannot find the blocks of {type(model).__name__}; "
                          "set train.align.block to a module name")
    index = default_layer(len(names)) if layer == -1 else layer
    if not 0 <= index < len(names):
        raise ConfigError(f"train.align.layer: {layer} is out of range for {len(names)} blocks; "
                          f"valid: 0..{len(names) - 1} (or -1 = {default_layer(len(names))}), "
                          f"i.e. {', '.join(names)}")
    return names[index]


class BlockCapture:
    """Forward hook that keeps the output of one named block, graph attached.

    ``select`` maps the block output to video tokens [B, F, N, D] (e.g.
    ``WamDiT.video_tokens``); identity when None. Use as a context manager or
    call :meth:`remove`.
    """

    def __init__(self, model: nn.Module, name: str,
                 select: Callable[[torch.Tensor], torch.Tensor] | None = None):
        self.name = name
        self.select = select
        self.output: torch.Tensor | None = None
        self._handle = model.get_submodule(name).register_forward_hook(self._hook)

    def _hook(self, _module: nn.Module, _inputs: Any, output: Any) -> None:
        out = output[0] if isinstance(output, tuple | list) else output
        self.output = self.select(out) if self.select is not None else out

    def pop(self) -> torch.Tensor:
        """The captured tokens of the last forward (and forget them)."""
        if self.output is None:
            raise RuntimeError(f"block {self.name!r} did not run in the last forward pass")
        out, self.output = self.output, None
        return out

    def remove(self) -> None:
        self._handle.remove()

    def __enter__(self) -> BlockCapture:
        return self

    def __exit__(self, *exc: object) -> None:
        self.remove()
