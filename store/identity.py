"""Cache identity: a fingerprint of the provenance and layout, and field-level differences."""

from __future__ import annotations

import json
import math
from typing import Any

from wam4d.errors import Wam4dError
from wam4d.fingerprint import digest

REBUILD_HINT = ("rebuild it with `wam4d extract --overwrite` (or point to another cache path / "
                "the configuration it was built with)")


class CacheMismatchError(Wam4dError):
    """An existing cache was built from a different teacher, preprocessing, dataset or layout."""

    def __init__(self, path: str, diffs: list[tuple[str, Any, Any]], detail: str = ""):
        self.path = path
        self.diffs = diffs
        self.fields = [name for name, _, _ in diffs]
        lines = [f"  {name}: cache has {_short(have)}, expected {_short(want)}"
                 for name, have, want in diffs[:12]]
        if len(diffs) > 12:
            lines.append(f"  ... and {len(diffs) - 12} more")
        body = "\n".join(lines) if lines else f"  {detail}"
        super().__init__(f"{path}: the feature cache does not match "
                         f"({', '.join(self.fields) or 'fingerprint'} differ"
                         f"{'s' if len(self.fields) == 1 else ''}):\n{body}\n{REBUILD_HINT}")


def _short(value: Any, limit: int = 80) -> str:
    text = json.dumps(value, sort_keys=True, default=str) if not isinstance(value, str) else repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def canonical(value: Any) -> Any:
    """JSON-safe, order-independent form of nested provenance (tuples -> lists, keys -> str)."""
    if isinstance(value, dict):
        return {str(k): canonical(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [canonical(v) for v in value]
    if hasattr(value, "tolist"):  # numpy scalars and arrays
        return canonical(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def fingerprint(provenance: dict[str, Any], layout: dict[str, Any]) -> str:
    """20 hex digits of sha256 over the canonical JSON of provenance and layout."""
    return digest({"provenance": canonical(provenance), "layout": canonical(layout)}, length=20,
                  compact=True)


def diff(have: Any, want: Any, prefix: str = "", *, subset: bool = False) -> list[tuple[str, Any, Any]]:
    """Dotted paths where two nested values differ, with both values.

    ``subset=True`` compares only the keys present in ``want`` (a partial expectation).
    """
    if isinstance(have, dict) and isinstance(want, dict):
        keys = sorted(set(want) if subset else set(have) | set(want), key=str)
        out = []
        for k in keys:
            name = f"{prefix}.{k}" if prefix else str(k)
            if k not in have:
                out.append((name, "<missing>", want[k]))
            elif k not in want:
                out.append((name, have[k], "<missing>"))
            else:
                out.extend(diff(have[k], want[k], name, subset=subset))
        return out
    if isinstance(have, list) and isinstance(want, list) and len(have) == len(want) and len(have) <= 64:
        out = []
        for i, (a, b) in enumerate(zip(have, want, strict=True)):
            out.extend(diff(a, b, f"{prefix}[{i}]", subset=subset))
        return out
    return [] if have == want else [(prefix or "<root>", have, want)]
