"""Re-read every episode of a feature cache through zarr and check it against its marker."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from wam4d.store.shards import PARTIAL_SUFFIX, data_checksum, first_nonfinite

if TYPE_CHECKING:
    from wam4d.store.cache import FeatureCache


@dataclass
class VerifyReport:
    """Per-episode outcome: ok, missing (nothing written), partial (data but no marker), corrupt."""

    ok: list[int] = field(default_factory=list)
    missing: list[int] = field(default_factory=list)
    partial: dict[int, str] = field(default_factory=dict)
    corrupt: dict[int, str] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return not (self.missing or self.partial or self.corrupt)

    def lines(self) -> list[str]:
        out = [f"ok: {len(self.ok)} episodes"]
        if self.missing:
            out.append(f"missing ({len(self.missing)}): {_ranges(self.missing)}")
        for title, items in (("partial", self.partial), ("corrupt", self.corrupt)):
            if items:
                out.append(f"{title} ({len(items)}):")
                out.extend(f"  episode {ep}: {why}" for ep, why in sorted(items.items()))
        return out


def _ranges(eps: list[int]) -> str:
    parts, start = [], None
    for i, e in enumerate(eps):
        if start is None:
            start = e
        if i + 1 == len(eps) or eps[i + 1] != e + 1:
            parts.append(str(start) if start == e else f"{start}-{e}")
            start = None
    return ", ".join(parts)


def _written_files(cache: FeatureCache, ep: int) -> list[str]:
    found = []
    for spec in cache.specs.values():
        shard = spec.shard(cache.path, ep)
        if shard.exists():
            found.append(spec.key)
        elif shard.parent.is_dir() and any(p.name.endswith(PARTIAL_SUFFIX) for p in shard.parent.iterdir()):
            found.append(spec.key + " (partial file)")
    return found


def check_episode(cache: FeatureCache, ep: int, marker: dict) -> str | None:
    """None when episode ``ep`` reads back exactly as its marker says, else the first problem."""
    if marker.get("fingerprint") != cache.fingerprint:
        return f"marker fingerprint {marker.get('fingerprint')} != cache {cache.fingerprint}"
    n = cache.episode_length(ep)
    if marker.get("frames") != n:
        return f"marker says {marker.get('frames')} frames, the cache layout {n}"
    fids, cids = marker.get("frame_ids"), marker.get("clip_ids")
    if not isinstance(fids, list) or not isinstance(cids, list) or len(fids) != n or len(cids) != n:
        return f"marker frame/clip ids are not {n} long"
    if any(b <= a for a, b in zip(fids, fids[1:], strict=False)):
        return "marker frame ids are not strictly increasing"
    sums = marker.get("checksums", {})
    for key, spec in cache.specs.items():
        shard = spec.shard(cache.path, ep)
        if not shard.exists():  # zarr would read the fill value instead
            return (f"{key}: shard file {shard.relative_to(cache.path)} missing "
                    "(deleted after the episode was marked done)")
        try:
            data = cache.array(key)[ep, :n]
        except Exception as err:  # zarr raises ValueError/OSError/... on damaged shards
            return f"{key}: unreadable ({type(err).__name__}: {str(err)[:120]})"
        if data_checksum(data, spec.chunk_frames, spec.fill) != sums.get(key):
            return f"{key}: checksum mismatch (data changed after it was marked done)"
        if first_nonfinite(data, spec.dtype) is not None:
            return f"{key}: non-finite values"
    return None


def verify_cache(cache: FeatureCache, progress: Callable[[int], None] | None = None) -> VerifyReport:
    """Check markers, shapes, checksums and finiteness of every episode."""
    report = VerifyReport()
    for ep in range(cache.num_episodes):
        marker = cache.marker(ep)
        if marker is None:
            if cache.marker_path(ep).exists():
                report.corrupt[ep] = "done marker unreadable"
            else:
                files = _written_files(cache, ep)
                if files:
                    report.partial[ep] = "no done marker; written: " + ", ".join(files)
                else:
                    report.missing.append(ep)
        else:
            problem = check_episode(cache, ep, marker)
            if problem is None:
                report.ok.append(ep)
            else:
                report.corrupt[ep] = problem
        if progress is not None:
            progress(1)
    return report


def stray_partials(cache: FeatureCache) -> list[str]:
    """Leftover ``*.partial`` files anywhere in the cache (interrupted writes)."""
    return sorted(str(p.relative_to(cache.path)) for p in cache.path.rglob(f"*{PARTIAL_SUFFIX}"))

