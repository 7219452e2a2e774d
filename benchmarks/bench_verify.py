"""What checking a feature cache's checksums costs before training, against reading it.

    .venv/bin/python benchmarks/bench_verify.py [--out runs/bench_verify] [--quick]

`wam4d train` (cached mode) checks every shard of the episodes it will read
before the first step (``FeatureCache.verify_shards``: crc32c of every chunk
through the memory map, and the episode checksum of the done marker). This
measures, for the two feature sizes of ``bench_store.py`` and a warm page
cache (the files were just written):

- ``verify_shards`` over all episodes (s and MB/s of stored bytes),
- ``wam4d cache verify``'s full re-read through zarr, for comparison,
- reading every cached frame once through ``cache.reader()`` after the
  check (one epoch's worth of cache reads, no checks left to do).

Prints a table and writes ``results.json`` into ``--out``.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from wam4d.store.cache import FeatureCache
from wam4d.store.verify import verify_cache

VIEW = "observation.images.corner3"


def _timed(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def bench_case(tmp: Path, n_eps: int, frames: int, grid: tuple[int, int], dim: int, reps: int) -> dict:
    path = tmp / f"c{grid[0] * grid[1]}x{dim}.zarr"
    cache = FeatureCache.create(path, provenance={"bench": True}, views={VIEW: {"features": dim}},
                                grids={VIEW: grid}, episode_lengths=[frames] * n_eps, fsync=False)
    rng = np.random.default_rng(0)
    x = rng.standard_normal((frames, grid[0] * grid[1], dim), dtype=np.float32)
    for ep in range(n_eps):
        cache.write_episode(ep, {VIEW: {"features": x}}, np.arange(frames), np.zeros(frames, np.int32))
    nbytes = sum(cache.spec(VIEW, "features").shard(path, ep).stat().st_size for ep in range(n_eps))
    eps = list(range(n_eps))

    def verify_shards() -> None:
        assert FeatureCache.open(path).verify_shards(eps) == []

    def zarr_verify() -> None:
        assert verify_cache(FeatureCache.open(path)).passed

    checked = FeatureCache.open(path)
    checked.verify_shards(eps)

    def read_all() -> None:
        reader = checked.reader()
        for ep in eps:
            reader.read(VIEW, "features", ep, np.arange(frames), raw=True)

    out = {"episodes": n_eps, "frames": frames, "tokens": grid[0] * grid[1], "dim": dim,
           "stored_mb": nbytes / 1e6}
    for name, fn in (("verify_shards", verify_shards), ("cache verify (zarr)", zarr_verify),
                     ("read every frame once", read_all)):
        s = _timed(fn, reps)
        out[name] = {"seconds": s, "mb_per_s": nbytes / 1e6 / s}
    return out


def main() -> None:
    from bench_store import cache_cases  # the sibling script: same command line and shapes

    args, cases = cache_cases(__doc__, "runs/bench_verify")
    results = {}
    with tempfile.TemporaryDirectory(dir=args.out) as tmpdir:
        for case, kw in cases.items():
            results[case] = bench_case(Path(tmpdir), reps=args.reps, **kw)
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    print(f"{'case':24s} {'MB':>7s}  {'verify_shards':>20s}  {'cache verify (zarr)':>20s}  "
          f"{'read every frame once':>22s}")
    for case, r in results.items():
        cells = [f"{r[k]['seconds']:7.3f} s {r[k]['mb_per_s']:6.0f} MB/s"
                 for k in ("verify_shards", "cache verify (zarr)", "read every frame once")]
        print(f"{case:24s} {r['stored_mb']:7.1f}  {cells[0]:>20s}  {cells[1]:>20s}  {cells[2]:>22s}")


if __name__ == "__main__":
    main()
