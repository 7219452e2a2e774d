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
    picture = None
    for step, pred in predictions:
        targets = [step + (k + 1) * stride for k in range(len(pred))]
        for k, j in enumerate(targets):
            if j >= len(frames):
                break
            gt = policy.resize(frames[j])
            ps[k].append(min(psnr(pred[k], gt), PSNR_CAP_DB))
            ss[k].append(ssim(pred[k], gt))
        if picture is None and targets and targets[-1] < len(frames) and step > 0:
            picture = (step, pred, [policy.resize(frames[j]) for j in targets],
                       policy.resize(frames[step]))
    if out_dir and name and picture is not None:
        from wam4d.eval.report import image_grid

        step, pred, gts, now = picture
        image_grid([[now, *pred], [now, *gts]], ["predicted", "simulator"],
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
    from wam4d.eval.runner import collect_models, run_conditions, run_dir

    if not hasattr(ctx.policy, "predict_video"):
        raise Wam4dError("eval videopred needs a policy that predicts video (a wam4d train checkpoint); "
                         f"eval.policy={ctx.cfg.policy} has none")
    conds = single_conditions(ctx.cfg, ctx.cfg.suite)
    summary = run_conditions(ctx, "videopred", conds, resume=resume, overwrite=overwrite,
                             episodes=ctx.cfg.videopred_episodes, videopred=True)
    out = run_dir(ctx, "videopred")
    result = {c.name: aggregate(read_episodes(out / c.name)) for c in conds}
    valid = [r for r in result.values() if sum(r["pairs"])]
    pairs = sum(sum(r["pairs"]) for r in valid)
    overall = {
        "psnr": sum(r["psnr"] * sum(r["pairs"]) for r in valid) / pairs if pairs else float("nan"),
        "ssim": sum(r["ssim"] * sum(r["pairs"]) for r in valid) / pairs if pairs else float("nan"),
        "pairs": pairs}
    perturbed = [r for name, r in result.items() if name != "clean" and sum(r["pairs"])]
    n_pert = sum(sum(r["pairs"]) for r in perturbed)
    if n_pert:
        overall["perturbed_psnr"] = sum(r["psnr"] * sum(r["pairs"]) for r in perturbed) / n_pert
        overall["perturbed_ssim"] = sum(r["ssim"] * sum(r["pairs"]) for r in perturbed) / n_pert
    doc = {"model": ctx.model, "frame_stride": int(ctx.policy.frame_stride), "conditions": result,
           "overall": overall, "success": {c: v["overall"]["success_rate"]
                                           for c, v in summary["conditions"].items()}}
    write_json_atomic(out / "videopred.json", doc)
    stride = int(ctx.policy.frame_stride)
    for metric in ("psnr", "ssim"):
        series = {c: ([(k + 1) * stride for k in range(len(r["pairs"]))], r[f"{metric}_by_horizon"])
                  for c, r in result.items() if sum(r["pairs"])}
        line_plot(series, out / f"{metric}_by_horizon.png", xlabel="frames ahead",
                  ylabel=metric.upper(), title=f"{ctx.model}: predicted vs simulated frames")
    root = Path(ctx.cfg.output) / "videopred"
    rows = []
    for model in collect_models(root):
        path = root / model / "videopred.json"
        if path.exists():
            import json

            o = json.loads(path.read_text())["overall"]
            rows.append([model, f"{o['psnr']:.2f}", f"{o['ssim']:.3f}",
                         f"{o.get('perturbed_psnr', float('nan')):.2f}",
                         f"{o.get('perturbed_ssim', float('nan')):.3f}", o["pairs"]])
    (root / "videopred.md").write_text(
        "# Video prediction (closed loop)\n\n" + markdown_table(
            ["Model", "PSNR", "SSIM", "PSNR (perturbed)", "SSIM (perturbed)", "pairs"], rows))
    print((root / "videopred.md").read_text())
    return doc
