"""Frozen-representation probes: does a WAM block encode where tokens move?

Two probe tasks, as in the paper's appendix, on the video tokens of the aligned
block (the WAM stays frozen; only the probe is trained):

* ``f2f`` (frame-to-frame position): from the token of position i in frame t,
  predict a distribution over the N positions of frame t+1;
* ``dest`` (source-to-destination): from the token of position i in the first
  frame, predict a distribution over the N positions of the last frame.

The target for source i is the teacher's correspondence distribution
``softmax_j(cos(z_src,i, z_dst,j) / tau)`` computed from the cached teacher
features on the same token grid. The probe is a small MLP
(LayerNorm -> Linear -> GELU -> Linear to N scores) trained with the soft
cross-entropy on training episodes and scored on held-out episodes with
:func:`wam4d.eval.metrics.distribution_metrics` (KL, CE, Top-1/5/10, mean rank).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from wam4d.eval.metrics import distribution_metrics

PROBE_KINDS = ("f2f", "dest")


def _unit(x: np.ndarray) -> np.ndarray:
    return x / (np.linalg.norm(x, axis=-1, keepdims=True) + 1e-12)


def correspondence(z_src: np.ndarray, z_dst: np.ndarray, tau: float) -> np.ndarray:
    """Teacher target distributions [..., N_src, N_dst] from features [..., N, D]."""
    s = _unit(np.asarray(z_src, np.float64)) @ np.swapaxes(_unit(np.asarray(z_dst, np.float64)), -1, -2)
    s = s / tau
    s -= s.max(axis=-1, keepdims=True)
    e = np.exp(s)
    return e / e.sum(axis=-1, keepdims=True)


def probe_pairs(h: np.ndarray, z: np.ndarray, kind: str, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """Inputs [M, Dh] and targets [M, N] of probe ``kind`` from windows h [W, F, N, Dh], z [W, F, N, Dz]."""
    if kind not in PROBE_KINDS:
        raise ValueError(f"probe kind {kind!r}; choose {', '.join(PROBE_KINDS)}")
    if h.shape[:3] != z.shape[:3] or h.shape[1] < 2:
        raise ValueError(f"need windows of >= 2 frames on the same grid, got {h.shape} and {z.shape}")
    if kind == "f2f":
        src, dst = list(range(h.shape[1] - 1)), list(range(1, h.shape[1]))
    else:
        src, dst = [0], [h.shape[1] - 1]
    xs = np.concatenate([h[:, s] for s in src], axis=0)  # [W*P, N, Dh]
    ts = np.concatenate([correspondence(z[:, s], z[:, d], tau) for s, d in zip(src, dst, strict=True)])
    n = h.shape[2]
    return xs.reshape(-1, xs.shape[-1]).astype(np.float32), ts.reshape(-1, n).astype(np.float64)


@dataclass(frozen=True)
class ProbeSettings:
    hidden: int = 256
    steps: int = 300
    lr: float = 3e-3
    weight_decay: float = 1e-4
    batch: int = 1024
    seed: int = 0


def train_probe(x_train: np.ndarray, t_train: np.ndarray, x_val: np.ndarray, t_val: np.ndarray,
                settings: ProbeSettings) -> dict[str, Any]:
    """Fit the probe MLP on (inputs, target distributions); metrics on the held-out pairs."""
    import torch
    from torch import nn

    torch.manual_seed(settings.seed)
    gen = torch.Generator().manual_seed(settings.seed)
    n = t_train.shape[1]
    probe = nn.Sequential(nn.LayerNorm(x_train.shape[1]), nn.Linear(x_train.shape[1], settings.hidden),
                          nn.GELU(), nn.Linear(settings.hidden, n))
    opt = torch.optim.AdamW(probe.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    xt, tt = torch.from_numpy(x_train).float(), torch.from_numpy(t_train).float()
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
        val_logits = probe(torch.from_numpy(x_val).float()).double().numpy()
        train_logits = probe(xt[: len(x_val) or 1]).double().numpy()
    out = distribution_metrics(t_val, val_logits)
    out["train"] = distribution_metrics(t_train[: len(train_logits)], train_logits)
    out["loss_curve"] = [losses[i] for i in np.linspace(0, len(losses) - 1, min(20, len(losses))).astype(int)]
    out["pairs"] = {"train": int(len(x_train)), "val": int(len(x_val))}
    out["chance"] = {"top1": 1.0 / n, "rank": (n + 1) / 2}
    return out


def run_probes(h_train: np.ndarray, z_train: np.ndarray, h_val: np.ndarray, z_val: np.ndarray,
               tau: float, settings: ProbeSettings) -> dict[str, Any]:
    """Both probe tasks on one block's tokens (train / held-out windows)."""
    out = {}
    for kind in PROBE_KINDS:
        x_tr, t_tr = probe_pairs(h_train, z_train, kind, tau)
        x_va, t_va = probe_pairs(h_val, z_val, kind, tau)
        out[kind] = train_probe(x_tr, t_tr, x_va, t_va, settings)
    return out


def run_probe(ctx: Any, *, resume: bool = False, overwrite: bool = False) -> dict[str, Any]:
    """Both probes on the aligned block of a checkpoint; JSON, markdown table, plot."""
    from wam4d.errors import Wam4dError
    from wam4d.eval.runner import aligned_block, collect_models, open_analysis
    from wam4d.eval.windows import load_window_tokens
    from wam4d.provenance import write_json_atomic
    from wam4d.store.cache import split_episodes

    cfg = ctx.cfg
    out, done = open_analysis(ctx, "probe", "summary.json", resume=resume, overwrite=overwrite)
    if done is not None:
        return done
    block = aligned_block(ctx, cfg.probe_layer)
    tokens = load_window_tokens(ctx, [block], max_windows=cfg.analysis_windows, t_flow=cfg.feature_t,
                                seed=cfg.seed)
    eps = tokens.episodes()
    train_eps, val_eps = split_episodes(sorted({int(e) for e in eps}), cfg.val_fraction, cfg.seed)
    if not train_eps or not val_eps:
        raise Wam4dError(f"probe: windows come from {len(set(eps.tolist()))} episode(s); at least two "
                         "are needed to hold some out (extract more episodes)")
    tr, va = np.isin(eps, train_eps), np.isin(eps, val_eps)
    h = tokens.h[block]
    settings = ProbeSettings(hidden=cfg.probe_hidden, steps=cfg.probe_steps, lr=cfg.probe_lr, seed=cfg.seed)
    result = run_probes(h[tr], tokens.z[tr], h[va], tokens.z[va], cfg.probe_tau, settings)
    summary = {"model": ctx.model, "block": block, "tau": cfg.probe_tau, "train_episodes": train_eps,
               "val_episodes": val_eps, "source": tokens.source, "probes": result}
    write_json_atomic(out / "summary.json", summary)
    _probe_plot(result, out / "probe.png", f"{ctx.model}, block {block}")
    root = out.parent
    models = {m: s for m, s in collect_models(root).items() if "probes" in s}
    (root / "probe.md").write_text(probe_table(models))
    write_json_atomic(root / "probe.json", {m: s["probes"] for m, s in models.items()})
    print((root / "probe.md").read_text())
    return summary


def probe_table(models: dict[str, dict[str, Any]]) -> str:
    """The paper's probe table: one section per probe, rows = models."""
    from wam4d.eval.report import markdown_table

    text = "# Trajectory probes (held-out episodes)\n"
    for kind, title in (("f2f", "Frame-to-frame position prediction"), ("dest", "Destination prediction")):
        rows = []
        for model, s in models.items():
            r = s["probes"][kind]
            rows.append([model, s["block"], f"{r['kl']:.4f}", f"{r['ce']:.4f}", f"{r['top1']:.4f}",
                         f"{r['top5']:.4f}", f"{r['top10']:.4f}", f"{r['rank']:.2f}",
                         f"{r['chance']['top1']:.4f}"])
        text += f"\n## {title}\n\n" + markdown_table(
            ["Model", "block", "KL", "CE", "Top-1", "Top-5", "Top-10", "Rank", "chance Top-1"], rows)
    return text


def _probe_plot(result: dict[str, Any], path: Any, title: str) -> None:
    from wam4d.eval.report import bar_plot

    rows = {kind: {k: result[kind][k] for k in ("top1", "top5", "top10")} for kind in PROBE_KINDS}
    bar_plot(rows, ["top1", "top5", "top10"], path, ylabel="held-out accuracy (%)", title=title)
