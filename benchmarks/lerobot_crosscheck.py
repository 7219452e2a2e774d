"""One LIBERO policy evaluated by two loops on the same fixed scenes: wam4d's own rollouts and
``lerobot-eval`` through the ``lerobot_policy_wam4d`` plugin (results/lerobot_crosscheck).

    .venv/bin/python benchmarks/lerobot_crosscheck.py WAM4D_EPISODES LEROBOT_EVAL_INFO \
        [--task libero_spatial/0] [--out crosscheck.json]

``WAM4D_EPISODES`` is the ``episodes.jsonl`` of a ``wam4d eval rollouts`` condition (episode k:
fixed scene k); ``LEROBOT_EVAL_INFO`` is lerobot-eval's ``eval_info.json`` of a run with
``--eval.batch_size=1`` (its episode k loads LIBERO's initial state k, one reset per episode).
Printed: both success rates with 95 % Wilson intervals, whether the intervals overlap, and the
scenes both solve, only one solves, or neither (with the exact two-sided McNemar p of the
discordant scenes: the flow noise differs between the loops, so single scenes may differ).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from scipy import stats as sps

from wam4d.stats import rate_interval


def wam4d_outcomes(path: Path, task: str) -> dict[int, bool]:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return {r["episode"]: bool(r["success"]) for r in rows if r["task"] == task}


def lerobot_outcomes(path: Path, task_id: int) -> dict[int, bool]:
    info = json.loads(path.read_text())
    (entry,) = [t for t in info["per_task"] if int(t["task_id"]) == task_id]
    return {k: bool(s) for k, s in enumerate(entry["metrics"]["successes"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("wam4d", type=Path)
    ap.add_argument("lerobot", type=Path)
    ap.add_argument("--task", default="libero_spatial/0")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    ours = wam4d_outcomes(args.wam4d, args.task)
    theirs = lerobot_outcomes(args.lerobot, int(args.task.rpartition("/")[2]))
    scenes = sorted(set(ours) & set(theirs))
    if not scenes or set(ours) != set(theirs):
        raise SystemExit(f"the two runs cover different scenes: wam4d {sorted(ours)[:5]}..., "
                         f"lerobot-eval {sorted(theirs)[:5]}... ({len(ours)} / {len(theirs)})")
    rows = {}
    for name, out in (("wam4d eval", ours), ("lerobot-eval", theirs)):
        k = sum(out[s] for s in scenes)
        lo, hi = rate_interval(k, len(scenes))
        rows[name] = {"successes": k, "episodes": len(scenes), "rate": k / len(scenes), "ci": [lo, hi]}
        print(f"{name:13} {k:3d} / {len(scenes)}  {100 * k / len(scenes):5.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]")
    (a, b) = rows.values()
    overlap = a["ci"][0] <= b["ci"][1] and b["ci"][0] <= a["ci"][1]
    cells = {"both": sum(ours[s] and theirs[s] for s in scenes),
             "only wam4d eval": sum(ours[s] and not theirs[s] for s in scenes),
             "only lerobot-eval": sum(theirs[s] and not ours[s] for s in scenes),
             "neither": sum(not ours[s] and not theirs[s] for s in scenes)}
    split = cells["only wam4d eval"] + cells["only lerobot-eval"]
    p = sps.binomtest(cells["only wam4d eval"], split).pvalue if split else 1.0
    print(f"intervals overlap: {overlap}; scenes: {cells}; McNemar exact p = {p:.3f}")
    if args.out:
        args.out.write_text(json.dumps({"task": args.task, "scenes": len(scenes), **rows,
                                        "intervals_overlap": overlap, "per_scene": cells,
                                        "mcnemar_p": p}, indent=2) + "\n")


if __name__ == "__main__":
    main()
