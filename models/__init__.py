"""The networks and their inference: backbones, heads, flow, the instruction embedding, the
checkpoint format and the policy. The train stage trains them, the eval stage runs them.

Backbones are registered here by name and imported on first use."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from wam4d.registry import Registry

if TYPE_CHECKING:
    from torch import nn

BACKBONES = Registry("backbone", {
    "wam_dit": "wam4d.models.wam_dit:build_wam_dit",
    "wan": "wam4d.models.wan:build_wan",
})


def rebuild_backbone(name: str, model_config: dict[str, Any]) -> nn.Module:
    """The backbone ``name`` with the architecture a checkpoint recorded (``meta.model_config``),
    its weights freshly initialised (load the checkpoint's into it); a backbone module may
    define ``from_checkpoint_config(model_config)`` for fields that need more than its builder."""
    builder = BACKBONES.get(name)
    rebuild = getattr(importlib.import_module(builder.__module__), "from_checkpoint_config", None)
    return rebuild(dict(model_config)) if rebuild is not None else builder("default", **model_config)
