"""Video prediction quality in closed loop: predicted future frames vs the simulator's.

At every decision step ``s`` of a rollout the policy also predicts its future
frames (``predict_video``: frames ``s + k * frame_stride``, k = 1..F, at the
model resolution). After the episode each prediction is compared with the
frame the policy actually observed at that step (the rendered, possibly
perturbed image, resized with the policy's own training resize): PSNR and SSIM
per horizon ``k`` (:mod:`wam4d.eval.metrics`). Predictions whose target lies
beyond the episode's end are skipped. Conditions: clean plus every suite
perturbation, ``eval.videopred_episodes`` episodes per task each.

Predicted frames take ``eval.videopred_flow_steps`` denoising steps (default 1:
one Euler step from pure noise is the model's mean prediction ``E[x | now]``
for an x-head, the predictor PSNR rewards; more steps draw a sample, sharper
and farther from the mean), averaged over ``eval.videopred_samples`` noise draws (default 8:
the one-step prediction still depends a little on its noise, and that dependence is error
on the pixels that do not move). Every score comes with two trivial predictors on the same pairs: *copy the
current frame* (no motion at all) and *the per-pixel mean of the training
frames* (recorded in the checkpoint). A model that does not beat the first
at a horizon has learnt nothing about motion there.

With ``eval.videopred_source=dataset`` the targets are demonstration frames: the training
dataset's held-out episodes, or every episode of ``eval.videopred_dataset``, a fresh collection
that was never used to choose settings (the world-model gate). The margin over copying then
also gets an interval over episodes (each episode's mean margin per horizon, Student t), and
``gate.json`` records it per horizon in frames.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from wam4d.errors import Wam4dError
from wam4d.eval.video_scores import score_predictions
from wam4d.provenance import write_json_atomic

# The predictors every model row is shown beside, as (key, label).
BASELINES = (("copy", "copy current frame"), ("mean", "training mean frame"))


def _pooled(scores: list[dict[str, Any]], prefix: str) -> dict[str, Any]:
    """Pair-weighted PSNR / SSIM per horizon and overall of one predictor."""
    h = max((len(s["pairs"]) for s in scores), default=0)
    pairs = [sum(s["pairs"][k] for s in scores if k < len(s["pairs"])) for k in range(h)]
    ps = [sum(s[f"{prefix}psnr_sum"][k] for s in scores if k < len(s["pairs"])) for k in range(h)]
    ss = [sum(s[f"{prefix}ssim_sum"][k] for s in scores if k < len(s["pairs"])) for k in range(h)]
    total = sum(pairs)
    return {"pairs": pairs,
            "psnr_by_horizon": [p / n if n else float("nan") for p, n in zip(ps, pairs, strict=True)],
            "ssim_by_horizon": [s / n if n else float("nan") for s, n in zip(ss, pairs, strict=True)],
            "psnr": sum(ps) / total if total else float("nan"),
            "ssim": sum(ss) / total if total else float("nan")}


def aggregate(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """Pair-weighted mean PSNR / SSIM per horizon and overall over episode scores, with the
    baselines on the same pairs under ``baselines`` and the model's margin over copying
    the current frame per horizon (``margin_vs_copy_db``)."""
    scores = [e["videopred"] for e in episodes if e.get("videopred")]
    out = _pooled(scores, "")
    out["baselines"] = {key: _pooled(scores, f"{key}_") for key, _ in BASELINES
                        if scores and all(f"{key}_psnr_sum" in s for s in scores)}
    copy = out["baselines"].get("copy")
    if copy:
        out["margin_vs_copy_db"] = [m - c for m, c in zip(out["psnr_by_horizon"],
                                                          copy["psnr_by_horizon"], strict=True)]
    return out


def episode_margins(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """The margin over copying per horizon with an interval over episodes: each episode's mean
    of (model PSNR - copy PSNR) over its pairs at that horizon, then a Student t interval
    (``stats.CONFIDENCE``) over those means. Records without an ``episode`` key count as their
    own episode."""
    from wam4d.stats import CONFIDENCE, t_quantile

    groups: dict[Any, list[dict[str, Any]]] = {}
    for i, e in enumerate(episodes):
        if e.get("videopred") and "copy_psnr_sum" in e["videopred"]:
            groups.setdefault(e.get("episode", f"record{i}"), []).append(e["videopred"])
    h = max((len(s["pairs"]) for g in groups.values() for s in g), default=0)
    margin, ci, counts = [], [], []
    for k in range(h):
        per_episode = []
        for scores in groups.values():
            n = sum(s["pairs"][k] for s in scores if k < len(s["pairs"]))
            if n:
                diff = sum(s["psnr_sum"][k] - s["copy_psnr_sum"][k] for s in scores if k < len(s["pairs"]))
                per_episode.append(diff / n)
        m = len(per_episode)
        mean = sum(per_episode) / m if m else float("nan")
        if m > 1:
            sd = (sum((x - mean) ** 2 for x in per_episode) / (m - 1)) ** 0.5
            half = t_quantile(0.5 + CONFIDENCE / 2, m - 1) * sd / m ** 0.5
        else:
            half = float("nan")
        margin.append(mean)
        ci.append([mean - half, mean + half])
        counts.append(m)
    return {"margin_db": margin, "ci": ci, "episodes": counts, "confidence": CONFIDENCE}


def gate_document(margins: dict[str, Any], stride: int, *, dataset: str, model: str,
                  sha256: str = "") -> dict[str, Any]:
    """``gate.json``: the margin over copying, its interval and its episode count per horizon
    (keyed by frames ahead); it passes where every lower bound is above 0."""
    horizons = {str((k + 1) * stride): {"margin_db": margins["margin_db"][k], "ci": margins["ci"][k],
                                        "episodes": margins["episodes"][k]}
                for k in range(len(margins["margin_db"]))}
    passes = bool(horizons) and all(h["ci"][0] > 0 for h in horizons.values())
    return {"horizons": horizons, "passes": passes, "confidence": margins["confidence"],
            "dataset": dataset, "model": model, "checkpoint_sha256": sha256}


def run_videopred(ctx: Any, *, resume: bool, overwrite: bool) -> dict[str, Any]:
    """Rollouts with predictions under clean + every suite perturbation; JSON, table, plot."""
    from wam4d.eval.rollout import read_episodes
    from wam4d.eval.runner import open_analysis, run_conditions, run_dir, single_conditions
    from wam4d.figures import line_plot

    if not hasattr(ctx.policy, "predict_video"):
        raise Wam4dError(f"eval.policy={ctx.cfg.policy}: videopred needs a policy that predicts video "
                         "(a `wam4d train` checkpoint), and this one predicts none")
    if ctx.cfg.videopred_source == "dataset":
        folder = "videopred-fresh" if ctx.cfg.videopred_dataset else "videopred-demos"
        out, done = open_analysis(ctx, folder, "videopred.json", resume=resume,
                                  overwrite=overwrite)
        if done is not None:
            return done
        name = "fresh demos" if ctx.cfg.videopred_dataset else "held-out demos"
        demo_root, records = demo_predictions(ctx, out)
        episodes = {name: records}
        success: dict[str, float] = {}
    else:
        conds = single_conditions(ctx.cfg, ctx.cfg.suite)
        summary = run_conditions(ctx, "videopred", conds, resume=resume, overwrite=overwrite,
                                 episodes=ctx.cfg.videopred_episodes, videopred=True)
        out = run_dir(ctx, "videopred")
        episodes = {c.name: read_episodes(out / c.name) for c in conds}
        success = {c: v["overall"]["success_rate"] for c, v in summary["conditions"].items()}
    result = {name: aggregate(eps) for name, eps in episodes.items()}
    every = [e for eps in episodes.values() for e in eps]
    overall = aggregate(every)
    overall["pairs"] = sum(overall["pairs"])
    perturbed = [e for name, eps in episodes.items() if name not in ("clean", "held-out demos", "fresh demos")
                 for e in eps]
    pert = aggregate(perturbed)
    if sum(pert["pairs"]):
        overall["perturbed_psnr"], overall["perturbed_ssim"] = pert["psnr"], pert["ssim"]
        for key, b in pert["baselines"].items():
            overall["baselines"][key]["perturbed_psnr"] = b["psnr"]
            overall["baselines"][key]["perturbed_ssim"] = b["ssim"]
    doc = {"model": ctx.model, "source": ctx.cfg.videopred_source,
           "frame_stride": int(ctx.policy.frame_stride), "conditions": result, "overall": overall,
           "success": success}
    if ctx.cfg.videopred_source == "dataset":
        overall["margin_by_episode"] = episode_margins(every)
        doc["dataset"] = demo_root
        write_json_atomic(out / "gate.json", gate_document(
            overall["margin_by_episode"], int(ctx.policy.frame_stride), dataset=doc["dataset"],
            model=ctx.model, sha256=getattr(ctx.policy, "sha256", "")))
    write_json_atomic(out / "videopred.json", doc)
    stride = int(ctx.policy.frame_stride)
    for metric in ("psnr", "ssim"):
        series = {c: ([(k + 1) * stride for k in range(len(r["pairs"]))], r[f"{metric}_by_horizon"])
                  for c, r in result.items() if sum(r["pairs"])}
        for key, label in BASELINES:
            b = overall["baselines"].get(key)
            if b and sum(b["pairs"]):
                series[f"{label} (all conditions)"] = (
                    [(k + 1) * stride for k in range(len(b["pairs"]))], b[f"{metric}_by_horizon"])
        line_plot(series, out / f"{metric}_by_horizon.png", xlabel="frames ahead",
                  ylabel=metric.upper(), title=f"{ctx.model}: predicted vs simulated frames")
    write_table(out.parent)
    print((out.parent / "videopred.md").read_text())
    return doc


def write_table(root: Path) -> None:
    """``videopred.md``: every model of ``root`` with its two baseline rows, per horizon."""
    from wam4d.figures import markdown_table

    rows = []
    for path in sorted(root.glob("*/videopred.json")):
        d = json.loads(path.read_text())
        o, stride = d["overall"], int(d.get("frame_stride", 1))
        predictors = [(path.parent.name, o)] + [
            (f"↳ {label}", o["baselines"][key]) for key, label in BASELINES
            if key in o.get("baselines", {})]
        for name, r in predictors:
            by_h = " / ".join(f"+{(k + 1) * stride}: {v:.2f}" for k, v in enumerate(r["psnr_by_horizon"]))
            margin = " / ".join(f"{m:+.2f}" for m in r.get("margin_vs_copy_db", []))
            rows.append([name, d.get("source", "sim"), by_h, f"{r['psnr']:.2f}", f"{r['ssim']:.3f}",
                         f"{r['perturbed_psnr']:.2f}" if "perturbed_psnr" in r else "—", margin or "",
                         o["pairs"]])
    (root / "videopred.md").write_text(
        "# Video prediction\n\nEach model is followed by the trivial predictors on the same "
        "frame pairs; the margin is the model's PSNR minus copying the current frame, per "
        "horizon.\n\n" + markdown_table(
            ["Predictor", "targets", "PSNR by horizon (dB)", "PSNR", "SSIM", "PSNR (perturbed)",
             "margin vs copy (dB)", "pairs"], rows))


def demo_dataset(ctx: Any) -> tuple[str, Any, list[int]]:
    """The demonstrations ``videopred`` scores: (root, what the loader reads of it, episodes).

    The training dataset's held-out split, or every episode of ``eval.videopred_dataset``, which
    must be another collection than the one the policy was trained on."""
    from wam4d.analysis.windows import open_training_dataset
    from wam4d.store.episodes import inspect_dataset

    policy = ctx.policy
    fresh = ctx.cfg.videopred_dataset
    if not fresh:
        root, info = open_training_dataset(ctx)
        split = (policy.meta.get("split") or {}).get("val")
        return root, info, list(split or range(len(info.episode_lengths)))
    if not Path(fresh).exists():
        raise Wam4dError(f"eval.videopred_dataset={fresh!r} does not exist; give a dataset that "
                         "`wam4d collect` wrote with another collect.seed")
    trained_on = policy.dataset_root
    if trained_on and Path(trained_on).resolve() == Path(fresh).resolve():
        raise Wam4dError(f"eval.videopred_dataset={fresh!r} is the dataset {ctx.model} was trained "
                         "on; a fresh validation collection needs its own `wam4d collect` run")
    ds_meta = policy.meta.get("dataset", {})
    info = inspect_dataset(fresh, policy.camera, ds_meta.get("state_key", "observation.state"),
                           ds_meta.get("action_key", "action"))
    return fresh, info, list(range(len(info.episode_lengths)))


def demo_predictions(ctx: Any, out: Path) -> tuple[str, list[dict[str, Any]]]:
    """Predictions from demonstration frames (see :func:`demo_dataset`) vs the frames that
    followed them, with the dataset's root; each record names its episode."""
    from wam4d.train.data import WindowSpec, build_windows, evenly, load_episodes

    policy = ctx.policy
    root, info, held_out = demo_dataset(ctx)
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
                                    flow_steps=ctx.cfg.videopred_flow_steps or ctx.cfg.flow_steps,
                                    samples=ctx.cfg.videopred_samples,
                                    seed=ctx.cfg.seed + i)
        clip = list(frames[t: t + spec.span + 1])
        records.append({"episode": int(ep), "videopred": score_predictions(
            clip, [(0, pred)], policy, out_dir=str(out) if i == 0 else "", name=f"episode{ep}_t{t}")})
    return root, records
