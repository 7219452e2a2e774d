"""How many probe sources move: the share of landing-probe sources whose points leave their cell.

Rebuilds the trajectory fields of a cache's windows (the probe's own code,
``wam4d.analysis.probe_targets``) and prints, per grid and probe kind, the share of
sources that the old rule (half of the points moved a whole cell) and the
``eval.probe_moving_share`` rule at several shares count as moving, and the
mean share of landed mass that leaves its own cell.

    python benchmarks/bench_probe_motion.py --cache runs/compare/metaworld_cpu_v2/caches/oracle-db333be9 \\
        --dataset runs/compare/metaworld_cpu_v2/dataset
"""

from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cache", required=True, help="feature cache of a trajectory-field teacher")
    p.add_argument("--dataset", required=True, help="the dataset the cache was made from")
    p.add_argument("--frame-stride", type=int, default=8, help="dataset frames between window frames")
    p.add_argument("--future-frames", type=int, default=2, help="future frames of a window")
    p.add_argument("--windows", type=int, default=56, help="windows (every 5th episode, every 12 frames)")
    p.add_argument("--grids", default="8,16", help="square grids to score (cells per side)")
    p.add_argument("--shares", default="0.05,0.1,0.25,0.5", help="moving shares to count")
    args = p.parse_args()

    from wam4d.analysis.probe_targets import ClipFields, field_targets
    from wam4d.store.cache import FeatureCache

    cache = FeatureCache.open(args.cache)
    fields = ClipFields(cache, cache.views[0], args.dataset)
    offsets = np.arange(args.future_frames + 1) * args.frame_stride
    windows = []
    for ep in cache.done_episodes()[::5]:
        ids, clips = cache.frame_ids(ep), cache.clip_ids(ep)
        for t in range(0, len(ids) - offsets[-1], 12):
            rows = t + offsets
            if len(np.unique(clips[rows])) == 1:
                windows.append((ep, ids[rows]))
    windows = windows[: args.windows]
    shares = [float(s) for s in args.shares.split(",")]
    print(f"{len(windows)} windows of frames {offsets.tolist()} from {args.cache}")
    for side in (int(g) for g in args.grids.split(",")):
        for share in shares:
            targets = field_targets((fields.window(ep, ids) for ep, ids in windows), (side, side),
                                    moving_share=share)
            for kind, t in targets.items():
                n = t.dist.shape[-1]
                leave = (1.0 - t.dist[..., np.arange(n), np.arange(n)])[t.keep]
                print(f"grid {side}x{side} {kind:4s} share {share:.2f}: moving {t.moving[t.keep].mean():.4f} "
                      f"of {int(t.keep.sum())} sources; mean mass leaving its cell {leave.mean():.4f}")


if __name__ == "__main__":
    main()
