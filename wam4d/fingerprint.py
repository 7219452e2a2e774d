"""What defines a result, declared once on the config fields, and the one fingerprint function.

Every config field (``wam4d.configtools.field``) states two things:

- ``result``: whether its value defines the stage's result. ``True`` (the
  default) or ``False``, or for the eval section the analyses whose result it
  defines (``("suite", "videopred")``), or ``"unless-default"``: a field added
  after results were recorded whose default does what those results did
  (``extract.clip_policy``); it enters a fingerprint only when set to another
  value, so the recorded results keep their fingerprints. Paths to an upstream artifact
  (``train.dataset``) are not part of the result: the artifact's own
  fingerprint stands for them.
- ``resume``: whether it may change when a run is resumed (``train.steps`` to
  train longer, ``train.num_workers``). A field with ``result=False`` and
  ``resume=False`` is an *input*: it does not enter a fingerprint, but
  resuming with another value is refused (``eval.checkpoint``).

The trainer's resume check, the eval stage's resume check, ``wam4d run``'s
stage skipping and ``wam4d compare``'s step fingerprints all read these
declarations through the functions here, and hash through :func:`digest`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any

from wam4d.config import EvalConfig
from wam4d.configtools import to_dict

# How image perturbations are drawn (eval/perturb.py), part of every rollout result's identity:
# 2 = one generator per (episode, step); 1 (before) drew from one generator per episode in render
# order, so a filmed episode (rendered every step) saw other noise than an unfilmed one.
IMAGE_DRAWS = 2
ROLLOUT_KINDS = ("rollouts", "suite", "clean2rand", "videopred", "libero-plus")  # analyses that roll policies out


def digest(obj: Any, *, length: int = 16, compact: bool = False) -> str:
    """Hex sha256 of the canonical JSON of ``obj`` (sorted keys), cut to ``length`` digits."""
    separators = (",", ":") if compact else None
    text = json.dumps(obj, sort_keys=True, default=str, separators=separators)
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def _declared(f: dataclasses.Field) -> tuple[bool | tuple[str, ...], bool]:
    return f.metadata.get("result", True), bool(f.metadata.get("resume", False))


def defines(f: dataclasses.Field, kind: str | None = None) -> bool:
    """Whether field ``f`` defines the result (of analysis ``kind``, for a per-analysis field)."""
    result, _ = _declared(f)
    if isinstance(result, tuple):
        return kind in result
    return result == "unless-default" or bool(result)


def result_fields(cls: type, kind: str | None = None) -> list[str]:
    """Names of the fields of config class ``cls`` that define its result (of ``kind``)."""
    return [f.name for f in dataclasses.fields(cls) if defines(f, kind)]


def resumable_fields(cls: type) -> frozenset[str]:
    """Names of the fields that may change when a run of ``cls`` is resumed."""
    return frozenset(f.name for f in dataclasses.fields(cls) if _declared(f)[1])


def resume_checked(cls: type, kind: str | None = None) -> list[str]:
    """Names that must not change on resume: result fields (of ``kind``) and inputs, unless
    declared resumable."""
    out = []
    for f in dataclasses.fields(cls):
        result, resume = _declared(f)
        if not resume and (defines(f, kind) or result is False):
            out.append(f.name)
    return out


def unless_default_values(cls: type) -> dict[str, Any]:
    """The plain defaults of the ``"unless-default"`` fields of ``cls``: what a config recorded
    before such a field existed did (read as such when it lacks the key)."""
    return {f.name: to_dict(_default(f)) for f in dataclasses.fields(cls)
            if _declared(f)[0] == "unless-default"}


def identity(section: Any, kind: str | None = None) -> dict[str, Any]:
    """The plain values of the fields of ``section`` that define its result (of ``kind``); an
    ``"unless-default"`` field only when it differs from its default."""
    out = {}
    for f in dataclasses.fields(section):
        if not defines(f, kind):
            continue
        value = getattr(section, f.name)
        if _declared(f)[0] == "unless-default" and value == _default(f):
            continue
        out[f.name] = to_dict(value)
    return out


def section_identity(kind: str, section: Any) -> dict[str, Any]:
    """The part of a section that a result of ``kind`` depends on (as its fields declare); an eval
    section's fields are those of analysis ``kind``. ``wam4d compare``'s steps and ``wam4d run``'s
    stages both use it."""
    d = identity(section, kind if isinstance(section, EvalConfig) else None)
    if isinstance(section, EvalConfig) and kind in ROLLOUT_KINDS:
        d["image_draws"] = IMAGE_DRAWS
    if kind == "train" and d.get("mode") == "baseline":
        d.pop("align", None)  # alignment settings are unused without a teacher
    return d


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else dataclasses.MISSING


__all__ = ["IMAGE_DRAWS", "ROLLOUT_KINDS", "defines", "digest", "identity", "result_fields",
           "resumable_fields", "resume_checked", "section_identity", "unless_default_values"]
