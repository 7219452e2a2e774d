"""Offscreen MuJoCo rendering helpers shared by the environments."""

from __future__ import annotations

from typing import Any


def close_renderer(renderer: Any) -> None:
    """Close a ``mujoco.Renderer`` (None is fine); EGL teardown errors at exit are harmless."""
    if renderer is None:
        return
    try:
        renderer.close()
    except Exception:  # noqa: BLE001 - EGL teardown errors at exit are harmless
        pass
