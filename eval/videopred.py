"""Video prediction quality in closed loop: predicted future frames vs the simulator's.

At every decision step ``s`` of a rollout the policy also predicts its future
frames (``predict_video``: frames ``s + k * frame_stride``, k = 1..F, at the
model resolution). After the episode each prediction is compared with the
frame the policy actually observed at that step (the rendered, possibly
perturbed image, resized with the policy's own training resize): PSNR and SSIM
per horizon ``k`` (:mod:`wam4d.eval.metrics`). Predictions whose target lies
beyond the episode's end are skipped. Conditions: clean plus every suite
perturbation, ``eval.videopred_episodes`` episodes per task each.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from wam4d.errors import Wam4dError
from wam4d.eval.metrics import PSNR_CAP_DB, psnr, ssim
from wam4d.provenance import write_json_atomic


def score_predictions(frames: list[np.ndarray], predictions: list[tuple[int, np.ndarray]], policy: Any,
                      *, out_dir: str = "", name: str = "") -> dict[str, Any]:
    """PSNR / SSIM per horizon of one episode's predictions (and a picture if ``out_dir``)."""
    stride = int(policy.frame_stride)
    horizons = max((len(p) for _, p in predictions), default=0)
    ps: list[list[float]] = [[] for _ in range(horizons)]
    ss: list[list[float]] = [[] for _ in range(horizons)]
    shown: list[tuple[int, np.ndarray]] = []  # predictions whose every target was observed
    for step, pred in predictions:
        targets = [step + (k + 1) * stride for k in range(len(pred))]
        for k, j in enumerate(targets):
            if j >= len(frames):
                break
            gt = policy.resize(frames[j])
            ps[k].append(min(psnr(pred[k], gt), PSNR_CAP_DB))
            ss[k].append(ssim(pred[k], gt))
        if targets and targets[-1] < len(frames):
            shown.append((step, pred))
    if out_dir and name and shown:
        from wam4d.eval.report import image_grid

        step, pred = shown[len(shown) // 2]
        now = policy.resize(frames[step])
        gts = [policy.resize(frames[step + (k + 1) * stride]) for k in range(len(pred))]
        image_grid([[now, *pred], [now, *gts]], ["predicted", "observed"],
                   ["now"] + [f"+{(k + 1) * stride}" for k in range(len(pred))],
                   Path(out_dir) / "pictures" / f"{name}.png", title=f"{name}, step {step}")
    return {"psnr_sum": [float(np.sum(v)) for v in ps], "ssim_sum": [float(np.sum(v)) for v in ss],
            "pairs": [len(v) for v in ps]}


def aggregate(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """Pair-weighted mean PSNR / SSIM per horizon and overall over episode scores."""
    scores = [e["videopred"] for e in episodes if e.get("videopred")]
    h = max((len(s["pairs"]) for s in scores), default=0)
    pairs = [sum(s["pairs"][k] for s in scores if k < len(s["pairs"])) for k in range(h)]
    ps = [sum(s["psnr_sum"][k] for s in scores if k < len(s["pairs"])) for k in range(h)]
    ss = [sum(s["ssim_sum"][k] for s in scores if k < len(s["pairs"])) for k in range(h)]
    total = sum(pairs)
    return {"pairs": pairs,
            "psnr_by_horizon": [p / n if n else float("nan") for p, n in zip(ps, pairs, strict=True)],
            "ssim_by_horizon": [s / n if n else float("nan") for s, n in zip(ss, pairs, strict=True)],
            "psnr": sum(ps) / total if total else float("nan"),
            "ssim": sum(ss) / total if total else float("nan")}


def run_videopred(ctx: Any, *, resume: bool, overwrite: bool) -> dict[str, Any]:
    """Rollouts with predictions under clean + every suite perturbation; JSON, table, plot."""
    from wam4d.eval.cli import single_conditions
    from wam4d.eval.report import line_plot, markdown_table
    from wam4d.eval.rollout import read_episodes
    from wam4d.eval.runner import open_analysis, run_conditions, run_dir

    if not hasattr(ctx.policy, "predict_video"):
        raise Wam4dError("eval videopred needs a policy that predicts video (a wam4d train checkpoint); "
                         f"eval.policy={ctx.cfg.policy} has none")
    if ctx.cfg.videopred_source == "dataset":
        out, done = open_analysis(ctx, "videopred-demos", "videopred.json", resume=resume,
                                  overwrite=overwrite)
        if done is not None:
            return done
        result = {"held-out demos": aggregate(demo_predictions(ctx, out))}
        success: dict[str, float] = {}
    else:
        conds = single_conditions(ctx.cfg, ctx.cfg.suite)
        summary = run_conditions(ctx, "videopred", conds, resume=resume, overwrite=overwrite,
                                 episodes=ctx.cfg.videopred_episodes, videopred=True)
        out = run_dir(ctx, "videopred")
        result = {c.name: aggregate(read_episodes(out / c.name)) for c in conds}
        success = {c: v["overall"]["success_rate"] for c, v in summary["conditions"].items()}
    valid = [r for r in result.values() if sum(r["pairs"])]
    pairs = sum(sum(r["pairs"]) for r in valid)
    overall = {
        "psnr": sum(r["psnr"] * sum(r["pairs"]) for r in valid) / pairs if pairs else float("nan"),
        "ssim": sum(r["ssim"] * sum(r["pairs"]) for r in valid) / pairs if pairs else float("nan"),
        "pairs": pairs}
    perturbed = [r for name, r in result.items() if name not in ("clean", "held-out demos")
                 and sum(r["pairs"])]
    n_pert = sum(sum(r["pairs"]) for r in perturbed)
    if n_pert:
        overall["perturbed_psnr"] = sum(r["psnr"] * sum(r["pairs"]) for r in perturbed) / n_pert
        overall["perturbed_ssim"] = sum(r["ssim"] * sum(r["pairs"]) for r in perturbed) / n_pert
    doc = {"model": ctx.model, "source": ctx.cfg.videopred_source,
           "frame_stride": int(ctx.policy.frame_stride), "conditions": result, "overall": overall,
           "success": success}
    write_json_atomic(out / "videopred.json", doc)
    stride = int(ctx.policy.frame_stride)
    for metric in ("psnr", "ssim"):
        series = {c: ([(k + 1) * stride for k in range(len(r["pairs"]))], r[f"{metric}_by_horizon"])
                  for c, r in result.items() if sum(r["pairs"])}
        line_plot(series, out / f"{metric}_by_horizon.png", xlabel="frames ahead",
                  ylabel=metric.upper(), title=f"{ctx.model}: predicted vs simulated frames")
    root = out.parent
    rows = []
    for path in sorted(root.glob("*/videopred.json")):
        d = json.loads(path.read_text())
        o = d["overall"]
        rows.append([path.parent.name, d.get("source", "sim"), f"{o['psnr']:.2f}", f"{o['ssim']:.3f}",
                     f"{o.get('perturbed_psnr', float('nan')):.2f}",
                     f"{o.get('perturbed_ssim', float('nan')):.3f}", o["pairs"]])
    (root / "videopred.md").write_text(
        "# Video prediction\n\n" + markdown_table(
            ["Model", "targets", "PSNR", "SSIM", "PSNR (perturbed)", "SSIM (perturbed)", "pairs"], rows))
    print((root / "videopred.md").read_text())
    return doc


def demo_predictions(ctx: Any, out: Path) -> list[dict[str, Any]]:
    """Predictions from held-out demonstration frames vs the frames that followed them."""
    from wam4d.train.data import WindowSpec, build_windows, evenly, inspect_dataset, load_episodes

    policy = ctx.policy
    root = ctx.cfg.dataset or ctx.info.dataset_root or policy.dataset_root
    if not root or not Path(root).exists():
        raise Wam4dError(f"training dataset {root!r} not found; set eval.dataset to its root")
    ds_meta = policy.meta.get("dataset", {})
    info = inspect_dataset(root, policy.camera, ds_meta.get("state_key", "observation.state"),
                           ds_meta.get("action_key", "action"))
    held_out = list((policy.meta.get("split") or {}).get("val") or range(len(info.episode_lengths)))
    spec = WindowSpec(policy.future_frames, policy.frame_stride, policy.action_chunk)
    windows = evenly(build_windows(held_out, dict(enumerate(info.episode_lengths)), spec),
                     ctx.cfg.analysis_windows)
    if not windows:
        raise Wam4dError(f"no held-out window of {spec.span + 1} frames in {root}")
    arrays = load_episodes(info, sorted({ep for ep, _ in windows}), info.frame_hw)
    records = []
    for i, (ep, t) in enumerate(windows):
        frames = arrays.frames[ep]
        pred = policy.predict_video(frames[t], arrays.state[ep][t], arrays.instruction[ep],
                                    flow_steps=ctx.cfg.flow_steps, seed=ctx.cfg.seed + i)
        clip = list(frames[t: t + spec.span + 1])
        records.append({"videopred": score_predictions(
            clip, [(0, pred)], policy, out_dir=str(out) if i == 0 else "", name=f"episode{ep}_t{t}")})
    return records
