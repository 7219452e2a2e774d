"""Small name -> object registries with lazy imports.

Entries are ``"module:attribute"`` strings so that listing names never imports
torch, mujoco or a teacher's weights; the object is imported on first use.
"""

from __future__ import annotations

import importlib
from typing import Any


class UnknownNameError(KeyError):
    """Raised for a name that is not registered; the message lists the valid ones."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


class Registry:
    """Maps names to lazily imported objects (classes or factories)."""

    def __init__(self, kind: str, entries: dict[str, str] | None = None):
        self.kind = kind
        self._entries: dict[str, str | Any] = dict(entries or {})

    def register(self, name: str, target: str | Any) -> None:
        self._entries[name] = target

    def names(self) -> list[str]:
        return sorted(self._entries)

    def __contains__(self, name: str) -> bool:
        return name in self._entries

    def check(self, name: str) -> None:
        if name not in self._entries:
            raise UnknownNameError(
                f"unknown {self.kind} {name!r}; available: {', '.join(self.names()) or '(none)'}"
            )

    def get(self, name: str) -> Any:
        self.check(name)
        target = self._entries[name]
        if isinstance(target, str):
            module, _, attr = target.partition(":")
            target = getattr(importlib.import_module(module), attr)
            self._entries[name] = target
        return target


TEACHERS = Registry("teacher", {
    "oracle": "wam4d.extract.oracle:OracleTeacher",
    "geometric": "wam4d.extract.geometric:GeometricTeacher",
    "random": "wam4d.extract.random_teacher:RandomTeacher",
    "shuffled": "wam4d.extract.shuffled:ShuffledTeacher",
    "trace_anything": "wam4d.extract.trace_anything:TraceAnythingTeacher",
})

BACKBONES = Registry("backbone", {
    "wam_dit": "wam4d.train.wam_dit:build_wam_dit",
})

PERTURBATIONS = Registry("perturbation", {
    "camera": "wam4d.eval.perturb_visual:CameraPose",
    "robot": "wam4d.eval.perturb:RobotInit",
    "language": "wam4d.eval.perturb_language:Language",
    "light": "wam4d.eval.perturb_visual:Lighting",
    "background": "wam4d.eval.perturb_visual:Background",
    "noise": "wam4d.eval.perturb:SensorNoise",
    "layout": "wam4d.eval.perturb:Layout",
})
