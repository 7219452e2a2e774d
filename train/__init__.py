"""The train stage: the world action model, its alignment losses and the trainer.

Backbones are registered here by name and imported on first use."""

from wam4d.registry import Registry

BACKBONES = Registry("backbone", {
    "wam_dit": "wam4d.train.wam_dit:build_wam_dit",
})
