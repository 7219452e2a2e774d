"""``wam4d cache info PATH`` and ``wam4d cache verify PATH``."""

from __future__ import annotations

import argparse
import json
from typing import Any

from wam4d.store.cache import FeatureCache
from wam4d.store.verify import stray_partials, verify_cache


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024:
            return f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


def info_lines(cache: FeatureCache) -> list[str]:
    """Human-readable summary: identity, layout, completeness and size."""
    done = cache.done_episodes()
    missing = [e for e in range(cache.num_episodes) if e not in set(done)]
    lengths = cache.layout["episode_lengths"]
    out = [f"cache:        {cache.path}",
           f"fingerprint:  {cache.fingerprint}",
           f"dtype:        {cache.dtype}" + (" (stored as uint16 bit patterns)"
                                             if cache.dtype == "bfloat16" else ""),
           f"episodes:     {len(done)} done / {cache.num_episodes} "
           f"({len(missing)} missing), {sum(lengths)} frames, {min(lengths)}-{max(lengths)} per episode",
           f"size on disk: {_size(cache.size_on_disk())}",
           "views:"]
    for view in cache.views:
        rows, cols = cache.grid(view)
        out.append(f"  {view}: grid {rows}x{cols} = {rows * cols} tokens")
        for name, dim in cache.features(view).items():
            spec = cache.spec(view, name)
            out.append(f"    {name}: dim {dim}, chunk {spec.chunk_frames} frames "
                       f"({_size(spec.chunk_frames * spec.frame_bytes)}), one shard file per episode")
    if missing:
        out.append(f"missing:      {missing[:20]}{' ...' if len(missing) > 20 else ''}")
    out.append("provenance:")
    out.extend("  " + line for line in json.dumps(cache.provenance, indent=2, sort_keys=True).splitlines())
    return out


def cli_cache(section: Any, args: argparse.Namespace) -> int:
    """Handler of ``wam4d cache``: ``info`` prints, ``verify`` exits 1 when anything is wrong."""
    cache = FeatureCache.open(args.path)
    if args.action == "info":
        print("\n".join(info_lines(cache)))
        return 0
    from wam4d.progress import bar

    with bar(total=cache.num_episodes, desc="verify", unit="ep") as progress:
        report = verify_cache(cache, progress=progress.update)
    strays = stray_partials(cache)
    print(f"verify {cache.path} (fingerprint {cache.fingerprint})")
    print("\n".join(report.lines()))
    if strays:
        print(f"stray partial files ({len(strays)}; removed when their episode is rewritten):")
        print("\n".join("  " + s for s in strays[:20]))
    if report.corrupt and getattr(args, "drop_corrupt", False):
        for ep in sorted(report.corrupt):
            cache.drop_marker(ep)
        print(f"dropped the done markers of {len(report.corrupt)} corrupt episode(s)")
    if report.passed:
        print("PASSED")
    else:
        hint = ("" if not report.corrupt or getattr(args, "drop_corrupt", False) else
                " (corrupt ones after `wam4d cache verify --drop-corrupt`)")
        print("FAILED: run `wam4d extract --resume` to write the missing, partial and corrupt "
              f"episodes{hint}, or rebuild with `wam4d extract --overwrite`")
    return 0 if report.passed else 1
