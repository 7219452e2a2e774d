"""Feature cache write and read speed against plain numpy files.

    .venv/bin/python benchmarks/bench_store.py [--out runs/bench_store] [--quick]

Two feature sizes: a small-token case (64 tokens x 32 dims) and a
Trace-Anything-sized case (320 tokens x 1024 dims), float16 on disk.

- write: MB/s of stored bytes for ``FeatureCache.write_episode`` (fsync on and
  off) against ``np.save`` of the same float16 arrays (with and without fsync),
  against zarr-python's own write path for the same layout, and with float32
  input (the teacher's output dtype; the cast is part of the cost both ways).
- layout: creating a padded cache vs one zarr array per episode.
- read: latency of one training window (3 frames, stride 4, random episode)
  and windows/s through a torch DataLoader (batch 32) with 0 and 2 workers,
  for the cache reader (memory map and zarr whole-episode modes), a zarr
  getitem per window, and ``np.load(mmap_mode="r")`` of per-episode .npy files.

Files live in the page cache after writing (warm reads), as during training
once the first epoch has touched them. Prints tables and writes results.json
and a figure into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import zarr
from zarr.codecs import Crc32cCodec

from wam4d.store.cache import FeatureCache

VIEW = "observation.images.corner3"
WINDOW = np.array([0, 4, 8])


def _mb_per_s(nbytes: int, seconds: float) -> float:
    return nbytes / 1e6 / seconds


def _make_cache(path: Path, n_eps: int, frames: int, grid: tuple[int, int], dim: int,
                fsync: bool) -> FeatureCache:
    return FeatureCache.create(path, provenance={"bench": True}, views={VIEW: {"features": dim}},
                               grids={VIEW: grid}, episode_lengths=[frames] * n_eps, fsync=fsync)


def bench_write(tmp: Path, n_eps: int, frames: int, grid: tuple[int, int], dim: int, reps: int) -> dict:
    tokens = grid[0] * grid[1]
    rng = np.random.default_rng(0)
    x32 = rng.standard_normal((frames, tokens, dim), dtype=np.float32)
    x16 = x32.astype(np.float16)
    nbytes = n_eps * x16.nbytes
    ids, clips = np.arange(frames), np.zeros(frames, np.int32)

    def npsave(fsync: bool, src: np.ndarray) -> float:
        d = tmp / "npy"
        shutil.rmtree(d, ignore_errors=True)
        d.mkdir()
        t = time.perf_counter()
        for e in range(n_eps):
            with open(d / f"ep{e}.npy", "wb") as fh:
                np.save(fh, src.astype(np.float16, copy=False))
                if fsync:
                    fh.flush()
                    os.fsync(fh.fileno())
        return time.perf_counter() - t

    def cache(fsync: bool, src: np.ndarray) -> float:
        shutil.rmtree(tmp / "w.zarr", ignore_errors=True)
        c = _make_cache(tmp / "w.zarr", n_eps, frames, grid, dim, fsync)
        t = time.perf_counter()
        for e in range(n_eps):
            c.write_episode(e, {VIEW: {"features": src}}, ids, clips)
        return time.perf_counter() - t

    def zarr_generic(_: bool, src: np.ndarray) -> float:
        shutil.rmtree(tmp / "g.zarr", ignore_errors=True)
        c = _make_cache(tmp / "g.zarr", n_eps, frames, grid, dim, False)
        spec = c.spec(VIEW, "features")
        arr = zarr.open_array(str(spec.directory(c.path)), mode="r+")
        t = time.perf_counter()
        for e in range(n_eps):
            arr[e, :frames] = src
        return time.perf_counter() - t

    def per_episode_arrays(_: bool, src: np.ndarray) -> float:
        shutil.rmtree(tmp / "p.zarr", ignore_errors=True)
        root = zarr.open_group(str(tmp / "p.zarr"), mode="w", zarr_format=3)
        chunk = _make_cache(tmp / "w2.zarr", 1, frames, grid, dim, False).spec(VIEW, "features").chunk_frames
        shutil.rmtree(tmp / "w2.zarr")
        shard = -(-frames // chunk) * chunk
        t = time.perf_counter()
        for e in range(n_eps):
            a = root.create_array(f"ep{e}", shape=src.shape, dtype="<f2", shards=(shard, tokens, dim),
                                  chunks=(chunk, tokens, dim), compressors=[Crc32cCodec()], fill_value=0)
            a[:] = src
        return time.perf_counter() - t

    out = {}
    cases = {"np.save": (npsave, False, x16), "np.save+fsync": (npsave, True, x16),
             "cache": (cache, False, x16), "cache+fsync": (cache, True, x16),
             "zarr setitem (same layout)": (zarr_generic, False, x16),
             "zarr array per episode": (per_episode_arrays, False, x16),
             "np.save (float32 input)": (npsave, False, x32), "cache (float32 input)": (cache, False, x32)}
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(reps):  # interleaved, so that load from other processes hits all alike
        for name, (fn, fsync, src) in cases.items():
            times[name].append(fn(fsync, src))
    for name, ts in times.items():
        out[name] = _mb_per_s(nbytes, statistics.median(ts))
        out[name + " [best]"] = _mb_per_s(nbytes, min(ts))
    return out


def bench_layout(tmp: Path, n_eps: int) -> dict:
    """Seconds to lay out n_eps episodes: padded (this cache) vs one array per episode."""
    shutil.rmtree(tmp / "l.zarr", ignore_errors=True)
    t = time.perf_counter()
    _make_cache(tmp / "l.zarr", n_eps, 200, (8, 8), 32, False)
    padded = time.perf_counter() - t
    root = zarr.open_group(str(tmp / "pl.zarr"), mode="w", zarr_format=3)
    t = time.perf_counter()
    for e in range(n_eps):
        root.create_array(f"ep{e}", shape=(200, 64, 32), dtype="<f2", shards=(200, 64, 32),
                          chunks=(200, 64, 32), compressors=[Crc32cCodec()], fill_value=0)
    per_ep = time.perf_counter() - t
    shutil.rmtree(tmp / "pl.zarr")
    return {"episodes": n_eps, "padded_create_s": padded, "per_episode_create_s": per_ep}


class Windows(torch.utils.data.Dataset):
    """Random 3-frame windows (stride 4) read through ``fetch(ep, frame_ids)``."""

    def __init__(self, fetch, n_eps: int, frames: int, count: int, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.fetch = fetch
        self.items = [(int(rng.integers(n_eps)), int(rng.integers(frames - WINDOW[-1])))
                      for _ in range(count)]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, k: int) -> torch.Tensor:
        ep, start = self.items[k]
        return torch.from_numpy(self.fetch(ep, start + WINDOW))


def _fetchers(cache: FeatureCache, npy_dir: Path) -> dict:
    mm = cache.reader(mode="auto")
    lru = cache.reader(mode="zarr", max_bytes=2**40)
    arr = zarr.open_array(str(cache.spec(VIEW, "features").directory(cache.path)), mode="r")
    opened: dict[int, np.ndarray] = {}

    def np_mmap(ep: int, rows: np.ndarray) -> np.ndarray:
        if ep not in opened:
            opened[ep] = np.load(npy_dir / f"ep{ep}.npy", mmap_mode="r")
        return opened[ep][rows].astype(np.float32)

    def zarr_get(ep: int, rows: np.ndarray) -> np.ndarray:
        return arr[ep, int(rows[0]):int(rows[-1]) + 1][rows - rows[0]].astype(np.float32)

    return {"cache reader (mmap)": lambda ep, r: mm.read(VIEW, "features", ep, r),
            "cache reader (mmap, raw float16)": lambda ep, r: mm.read(VIEW, "features", ep, r, raw=True),
            "cache reader (zarr episodes)": lambda ep, r: lru.read(VIEW, "features", ep, r),
            "zarr getitem per window": zarr_get,
            "np.load(mmap_mode='r')": np_mmap}


def bench_read(tmp: Path, n_eps: int, frames: int, grid: tuple[int, int], dim: int, windows: int) -> dict:
    tokens = grid[0] * grid[1]
    c = _make_cache(tmp / "r.zarr", n_eps, frames, grid, dim, False)
    npy = tmp / "rnpy"
    npy.mkdir(exist_ok=True)
    for e in range(n_eps):
        x = np.random.default_rng(e).standard_normal((frames, tokens, dim), dtype=np.float32)
        c.write_episode(e, {VIEW: {"features": x}}, np.arange(frames), np.zeros(frames, np.int32))
        np.save(npy / f"ep{e}.npy", x.astype(np.float16))
    out = {}
    for name, fetch in _fetchers(c, npy).items():
        ds = Windows(fetch, n_eps, frames, windows)
        ref = Windows(_fetchers(c, npy)["np.load(mmap_mode='r')"], n_eps, frames, 4)
        assert torch.equal(ds[0].float(), ref[0]), name  # every path returns the same numbers
        first = time.perf_counter()
        ds[0]
        first = time.perf_counter() - first
        lat = []
        for k in range(1, min(len(ds), 400)):
            t = time.perf_counter()
            ds[k]
            lat.append(time.perf_counter() - t)
        row = {"first_ms": first * 1e3, "median_ms": statistics.median(lat) * 1e3,
               "p95_ms": float(np.percentile(lat, 95)) * 1e3}
        for workers in (0, 2):
            loader = torch.utils.data.DataLoader(ds, batch_size=32, num_workers=workers, shuffle=False,
                                                 multiprocessing_context="fork" if workers else None)
            t = time.perf_counter()
            n = sum(b.shape[0] for b in loader)
            row[f"windows_per_s_{workers}w"] = n / (time.perf_counter() - t)
        out[name] = row
    return out


def _figure(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(14, 8))
    for col, (case, res) in enumerate(results["cases"].items()):
        w = {k: v for k, v in res["write_mb_s"].items() if not k.endswith(" [best]")}
        axes[0, col].barh(list(w), list(w.values()), color="tab:blue")
        axes[0, col].set_title(f"write MB/s, {case}")
        r = res["read"]
        names = list(r)
        y = np.arange(len(names))
        for k, workers in enumerate((0, 2)):
            axes[1, col].barh(y + 0.4 * k, [r[n][f"windows_per_s_{workers}w"] for n in names], 0.4,
                              label=f"{workers} workers")
        axes[1, col].set_yticks(y + 0.2, names)
        axes[1, col].set_xscale("log")
        axes[1, col].set_title(f"read windows/s (batch 32), {case}")
        axes[1, col].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def cache_cases(doc: str, out: str) -> tuple[argparse.Namespace, dict[str, dict]]:
    """The command line (--out, --quick, --reps) and the two cache shapes of the store
    benchmarks (the embedded default's and Trace Anything's); --quick shrinks them."""
    ap = argparse.ArgumentParser(allow_abbrev=False, description=doc.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path(out))
    ap.add_argument("--quick", action="store_true", help="tiny sizes (checks that it runs)")
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    cases = {"64 tokens x 32 dims": dict(grid=(8, 8), dim=32, n_eps=100, frames=200),
             "320 tokens x 1024 dims": dict(grid=(16, 20), dim=1024, n_eps=8, frames=120)}
    if args.quick:
        cases = {k: {**v, "n_eps": 3, "frames": 24} for k, v in cases.items()}
        args.reps = 1
    return args, cases


def main() -> None:
    args, cases = cache_cases(__doc__, "runs/bench_store")
    windows = 64 if args.quick else 2000
    results = {"cases": {}, "torch_threads": torch.get_num_threads(), "cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory(dir=args.out) as tmpdir:
        tmp = Path(tmpdir)
        results["layout"] = bench_layout(tmp, 20 if args.quick else 1000)
        for case, kw in cases.items():
            res = {"write_mb_s": bench_write(tmp, reps=args.reps, **kw),
                   "read": bench_read(tmp, windows=windows, **kw), "params": kw}
            results["cases"][case] = res
            for p in ("r.zarr", "rnpy", "w.zarr", "g.zarr", "p.zarr", "npy"):
                shutil.rmtree(tmp / p, ignore_errors=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    _figure(results, args.out / "bench_store.png")
    lay = results["layout"]
    print(f"layout: {lay['episodes']} episodes: padded create {lay['padded_create_s']:.3f} s, "
          f"one array per episode {lay['per_episode_create_s']:.2f} s")
    for case, res in results["cases"].items():
        print(f"\n## {case}  ({res['params']['n_eps']} episodes x {res['params']['frames']} frames)")
        w = res["write_mb_s"]
        print(f"write  {'(median of ' + str(args.reps) + ' / best)':34s}")
        for name in [k for k in w if not k.endswith(" [best]")]:
            print(f"write  {name:34s} {w[name]:7.0f} / {w[name + ' [best]']:5.0f} MB/s  "
                  f"({w[name] / w['np.save']:4.0%} / {w[name + ' [best]'] / w['np.save [best]']:4.0%} "
                  "of np.save)")
        for name, r in res["read"].items():
            print(f"read   {name:34s} first {r['first_ms']:7.2f} ms  median {r['median_ms']:6.3f} ms  "
                  f"p95 {r['p95_ms']:6.3f} ms  {r['windows_per_s_0w']:8.0f} win/s (0 workers)  "
                  f"{r['windows_per_s_2w']:8.0f} win/s (2 workers)")
    print(f"\nwrote {args.out / 'results.json'} and {args.out / 'bench_store.png'}")


if __name__ == "__main__":
    main()
