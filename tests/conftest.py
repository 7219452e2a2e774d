"""Shared fixtures. Each stage keeps its fixtures in its own plugin module."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("WAM4D_QUIET", "1")

pytest_plugins = ["fixtures_collect", "fixtures_extract", "fixtures_train"]
