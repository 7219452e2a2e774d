"""Frozen-representation probes: does a WAM block encode where tokens move?

Two probe tasks, as in the paper's appendix, on the video tokens of the aligned
block (the WAM stays frozen; only the probe is trained):

* ``f2f`` (frame-to-frame position): from the token of position i in frame t,
  predict a distribution over the N positions of frame t+1;
* ``dest`` (source-to-destination): from the token of position i in the first
  frame, predict a distribution over the N positions of the last frame.

Targets (:mod:`wam4d.analysis.probe_targets`): for the trajectory-field teachers,
where the source token's points land (the fraction in each cell); otherwise
the paper's softmax of teacher-feature cosines. The probe is a small MLP
(LayerNorm -> Linear -> GELU -> Linear to N scores) trained with the soft
cross-entropy on training episodes and scored on held-out episodes with
:func:`wam4d.analysis.probe_baselines.distribution_metrics` (KL, CE, Top-1/5/10, mean
rank), over all sources and over the moving ones. Beside every model the
summary holds the baselines of :mod:`wam4d.analysis.probe_baselines` on the same
held-out sources: position only (own cell; train prior), the untrained WAM and
chance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from wam4d.analysis.probe_baselines import (
    BASELINES,
    LABELS,
    ProbeSet,
    position_baselines,
    scored,
    untrained_policy,
)
from wam4d.analysis.probe_targets import (
    PROBE_KINDS,
    Targets,
    choose_form,
    correspondence,
    cosine_targets,
    frame_pairs,
    window_targets,
)

__all__ = ["PROBE_KINDS", "ProbeSettings", "correspondence", "cosine_targets", "probe_set", "run_probe",
           "run_probes", "train_probe"]


def probe_set(h: np.ndarray, targets: Targets, kind: str) -> ProbeSet:
    """Probe pairs of ``kind`` from windows h [W, F, N, Dh] and their targets (sources with a target)."""
    w, f, n = h.shape[:3]
    if targets.dist.shape[:3] != (w, len(frame_pairs(f, kind)), n):
        raise ValueError(f"targets {targets.dist.shape} do not match the {kind} pairs of tokens {h.shape}")
    x = np.stack([h[:, s] for s, _ in frame_pairs(f, kind)], axis=1)  # [W, P, N, Dh]
    cells = np.broadcast_to(np.arange(n), targets.keep.shape)
    keep = targets.keep
    return ProbeSet(x[keep].astype(np.float32), targets.dist[keep].astype(np.float64), cells[keep],
                    targets.moving[keep])


@dataclass(frozen=True)
class ProbeSettings:
    hidden: int = 256
    steps: int = 300
    lr: float = 3e-3
    weight_decay: float = 1e-4
    batch: int = 1024
    seed: int = 0


def train_probe(train: ProbeSet, val: ProbeSet, settings: ProbeSettings) -> dict[str, Any]:
    """Fit the probe MLP on the training pairs; metrics on the held-out pairs.

    Runs on one CPU thread: the probe's matrices are small, and on a busy 2-core
    machine two threads made 200 steps 7x slower (34 s vs 4.6 s).
    """
    import torch

    if not len(train) or not len(val):
        raise ValueError(f"{len(train)} training and {len(val)} held-out probe sources have a target")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _fit(train, val, settings)
    finally:
        torch.set_num_threads(threads)


def _fit(train: ProbeSet, val: ProbeSet, settings: ProbeSettings) -> dict[str, Any]:
    import torch
    from torch import nn

    torch.manual_seed(settings.seed)
    gen = torch.Generator().manual_seed(settings.seed)
    n, d = train.target.shape[1], train.x.shape[1]
    probe = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, settings.hidden), nn.GELU(),
                          nn.Linear(settings.hidden, n))
    opt = torch.optim.AdamW(probe.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    xt, tt = torch.from_numpy(train.x).float(), torch.from_numpy(train.target).float()
    losses = []
    for _ in range(settings.steps):
        idx = torch.randint(0, len(xt), (min(settings.batch, len(xt)),), generator=gen)
        logp = torch.log_softmax(probe(xt[idx]), dim=-1)
        loss = -(tt[idx] * logp).sum(-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    probe.eval()
    with torch.no_grad():
        val_logits = probe(torch.from_numpy(val.x).float()).double().numpy()
        train_logits = probe(xt[: len(val)]).double().numpy()
    out = scored(val.target, val_logits, val.moving)
    out["train"] = scored(train.target[: len(train_logits)], train_logits, train.moving[: len(train_logits)])
    out["loss_curve"] = [losses[i] for i in np.linspace(0, len(losses) - 1, min(20, len(losses))).astype(int)]
    out["pairs"] = {"train": int(len(train)), "val": int(len(val))}
    out["chance"] = {"top1": 1.0 / n, "rank": (n + 1) / 2}
    return out


def run_probes(h_train: np.ndarray, t_train: dict[str, Targets], h_val: np.ndarray, t_val: dict[str, Targets],
               settings: ProbeSettings, grid: tuple[int, int] | None = None,
               untrained: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, Any]:
    """Both probe tasks on one block's tokens (train / held-out windows), with the baselines.

    ``grid`` (rows, cols) of the tokens enables the position baselines (default:
    square); ``untrained`` = (train, held-out) tokens of the untrained WAM.
    Returns ``{"probes": {kind: metrics}, "baselines": {name: {kind: metrics}}}``.
    """
    n = h_train.shape[2]
    grid = grid or (int(round(np.sqrt(n))), n // int(round(np.sqrt(n))))
    probes: dict[str, Any] = {}
    baselines: dict[str, dict[str, Any]] = {name: {} for name in BASELINES if untrained or name != "untrained"}
    for kind in PROBE_KINDS:
        tr, va = probe_set(h_train, t_train[kind], kind), probe_set(h_val, t_val[kind], kind)
        probes[kind] = train_probe(tr, va, settings)
        for name, res in position_baselines(tr, va, grid).items():
            baselines[name][kind] = res
        if untrained is not None:
            res = train_probe(probe_set(untrained[0], t_train[kind], kind),
                              probe_set(untrained[1], t_val[kind], kind), settings)
            baselines["untrained"][kind] = {k: v for k, v in res.items() if k not in ("loss_curve", "train")}
    return {"probes": probes, "baselines": baselines}


def run_probe(ctx: Any, *, resume: bool = False, overwrite: bool = False) -> dict[str, Any]:
    """Both probes on the aligned block of a checkpoint, with baselines; JSON, markdown table, plot."""
    from wam4d.analysis.windows import load_window_tokens, open_cache
    from wam4d.errors import Wam4dError
    from wam4d.eval.runner import aligned_block, collect_models, open_analysis
    from wam4d.provenance import write_json_atomic
    from wam4d.store.episodes import split_episodes

    cfg = ctx.cfg
    out, done = open_analysis(ctx, "probe", "summary.json", resume=resume, overwrite=overwrite)
    if done is not None:
        return done
    block = aligned_block(ctx, cfg.probe_layer)
    cache = open_cache(ctx)[0]  # the target form is checked before the slow part
    form = choose_form(cfg.probe_target, ((cache.provenance or {}).get("teacher") or {}).get("name"))
    init, init_seed = untrained_policy(ctx.policy)
    tokens = load_window_tokens(ctx, [block], max_windows=cfg.analysis_windows, t_flow=cfg.feature_t,
                                seed=cfg.seed, others={"untrained": init})
    eps = tokens.episodes()
    train_eps, val_eps = split_episodes(sorted({int(e) for e in eps}), cfg.val_fraction, cfg.seed)
    if not train_eps or not val_eps:
        raise Wam4dError(f"eval.analysis_windows: the probe's windows come from "
                         f"{len(set(eps.tolist()))} episode(s); at least two are needed to hold some "
                         "out (extract more episodes)")
    grid = tuple(int(g) for g in ctx.policy.model.cfg.grid)
    targets = window_targets(tokens, form, cfg.probe_tau, grid, cfg.probe_moving_share)
    tr, va = np.isin(eps, train_eps), np.isin(eps, val_eps)
    h, hu = tokens.h[block], tokens.others["untrained"][block]
    settings = ProbeSettings(hidden=cfg.probe_hidden, steps=cfg.probe_steps, lr=cfg.probe_lr, seed=cfg.seed)
    result = run_probes(h[tr], {k: t.select(tr) for k, t in targets.items()}, h[va],
                        {k: t.select(va) for k, t in targets.items()}, settings, grid, (hu[tr], hu[va]))
    about = {"form": form, "teacher": tokens.source.get("teacher"), "tau": cfg.probe_tau if form == "cosine" else None,
             "counts": {k: t.counts for k, t in targets.items()},
             "moving_share": {k: float(t.moving[t.keep].mean()) for k, t in targets.items()}}
    summary = {"model": ctx.model, "block": block, "tau": cfg.probe_tau, "target": about,
               "train_episodes": train_eps, "val_episodes": val_eps, "source": tokens.source,
               "untrained_seed": init_seed, **result}
    write_json_atomic(out / "summary.json", summary)
    _probe_plot(summary, out / "probe.png", f"{ctx.model}, block {block}")
    root = out.parent
    models = {m: s for m, s in collect_models(root).items() if "probes" in s}
    (root / "probe.md").write_text(probe_table(models))
    write_json_atomic(root / "probe.json", {m: {"probes": s["probes"], "baselines": s.get("baselines", {})}
                                            for m, s in models.items()})
    print((root / "probe.md").read_text())
    return summary


METRICS = (("kl", "KL", 4), ("ce", "CE", 4), ("top1", "Top-1", 4), ("top5", "Top-5", 4),
           ("top10", "Top-10", 4), ("rank", "Rank", 2))


def _cells(r: dict[str, Any] | None) -> list[str]:
    return [f"{r[k]:.{digits}f}" for k, _, digits in METRICS] if r else ["—"] * len(METRICS)


def _baseline_rows(models: dict[str, dict[str, Any]], kind: str, subset: str) -> list[list[Any]]:
    """One row per baseline and distinct value (shared by models with the same windows and seed)."""
    rows, seen = [], {}
    for name in BASELINES:
        for model, s in models.items():
            r = (s.get("baselines") or {}).get(name, {}).get(kind)
            if r is None:
                continue
            r = r if subset == "all" else r.get("moving")
            key = (name, repr(r))
            if key in seen:
                continue
            seen[key] = model
            label = LABELS[name] + (f", seed {s.get('untrained_seed')}" if name == "untrained" else "")
            rows.append([f"_{label}_ ({model})" if len(models) > 1 else f"_{label}_", "", *_cells(r)])
    return rows


def probe_table(models: dict[str, dict[str, Any]]) -> str:
    """The paper's probe table, all sources and moving sources, with the baselines as extra rows."""
    from wam4d.figures import markdown_table

    text = "# Trajectory probes (held-out episodes)\n"
    forms = sorted({str((s.get("target") or {}).get("form", "cosine")) for s in models.values()})
    text += ("\nTargets: " + ", ".join(forms) + " (landing: the fraction of a source token's points in "
             "each destination cell; cosine: softmax of teacher-feature cosines). Moving sources: at least "
             "half of their points moved by one cell or more (cosine: arg-max not the own position).\n")
    for kind, title in (("f2f", "Frame-to-frame position prediction"), ("dest", "Destination prediction")):
        for subset, what in (("all", "all sources"), ("moving", "moving sources")):
            rows = []
            for model, s in models.items():
                r = s["probes"][kind]
                rows.append([model, s["block"], *_cells(r if subset == "all" else r.get("moving"))])
            rows += _baseline_rows(models, kind, subset)
            counts = {f"{s['probes'][kind].get('sources', {}).get(subset, '?')}" for s in models.values()}
            text += f"\n## {title}, {what} ({'/'.join(sorted(counts))} held-out sources)\n\n" + markdown_table(
                ["Model", "block", *[h for _, h, _ in METRICS]], rows)
    return text


def _probe_plot(summary: dict[str, Any], path: Any, title: str) -> None:
    from wam4d.figures import bar_plot

    rows = {kind: {k: summary["probes"][kind][k] for k in ("top1", "top5", "top10")} for kind in PROBE_KINDS}
    for name in ("position_prior", "untrained"):
        for kind, r in (summary.get("baselines") or {}).get(name, {}).items():
            rows[f"{kind}: {LABELS[name]}"] = {k: r[k] for k in ("top1", "top5", "top10")}
    bar_plot(rows, ["top1", "top5", "top10"], path, ylabel="held-out accuracy (%)", title=title)
