"""Representation similarity between a WAM's tokens and a teacher's, free of dimensions.

The two models' features live in spaces of different width, so they are compared
through their token-to-token geometry (representational similarity): per
sample (one frame, or one frame pair for differences) the cosine-similarity
matrix among its N tokens is built for each model; the similarity of the two
models is the cosine between the two matrices' off-diagonal entries after
centring, i.e. their Pearson correlation, in [-1, 1] (0 = unrelated, negative
= opposite structure). It needs no fitted map and is invariant to rotations and
scalings of either feature space.

``absolute`` compares the features of each frame; ``difference`` compares the
frame-to-frame differences ``X[f+1] - X[f]`` (the quantity 4D-WAM's motion
loss aligns), as in the paper's Fig. 2.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _token_cosines(x: np.ndarray) -> np.ndarray:
    """[S, N, D] -> [S, N*(N-1)] off-diagonal token cosine similarities, centred per sample."""
    x = np.asarray(x, np.float64)
    x = x / (np.linalg.norm(x, axis=-1, keepdims=True) + 1e-12)
    g = x @ np.swapaxes(x, -1, -2)
    n = g.shape[-1]
    off = g[:, ~np.eye(n, dtype=bool)]
    return off - off.mean(axis=1, keepdims=True)


def structure_similarity(a: np.ndarray, b: np.ndarray) -> float:
    """Mean over samples of the correlation of token-similarity structures of ``a`` and ``b``.

    ``a`` [S, N, Da] and ``b`` [S, N, Db] hold the same S samples and N tokens.
    """
    if a.shape[:2] != b.shape[:2] or a.ndim != 3 or b.ndim != 3:
        raise ValueError(f"need [S, N, D] arrays with equal S and N, got {a.shape} and {b.shape}")
    if a.shape[1] < 3:
        raise ValueError("need at least 3 tokens per sample")
    ga, gb = _token_cosines(a), _token_cosines(b)
    num = (ga * gb).sum(axis=1)
    den = np.linalg.norm(ga, axis=1) * np.linalg.norm(gb, axis=1)
    valid = den > 1e-12
    if not valid.any():
        return float("nan")
    return float(np.mean(num[valid] / den[valid]))


def layer_similarity(h: np.ndarray, z: np.ndarray) -> dict[str, float]:
    """Absolute and frame-difference similarity of WAM tokens ``h`` [W, F, N, Dh] to
    teacher tokens ``z`` [W, F, N, Dz] (same windows, frames and token grid)."""
    if h.shape[:3] != z.shape[:3]:
        raise ValueError(f"WAM tokens {h.shape} and teacher tokens {z.shape} must share [W, F, N]")
    w, f, n = h.shape[:3]
    out = {"absolute": structure_similarity(h.reshape(w * f, n, -1), z.reshape(w * f, n, -1))}
    if f >= 2:
        dh, dz = np.diff(h, axis=1), np.diff(z, axis=1)
        out["difference"] = structure_similarity(dh.reshape(w * (f - 1), n, -1),
                                                 dz.reshape(w * (f - 1), n, -1))
    else:
        out["difference"] = float("nan")
    return out


def run_similarity(ctx: Any, *, resume: bool = False, overwrite: bool = False) -> dict[str, Any]:
    """Similarity of every block's video tokens to the teacher's; JSON, table, line plot."""
    from wam4d.analysis.windows import load_window_tokens
    from wam4d.eval.runner import collect_models, open_analysis
    from wam4d.figures import line_plot, markdown_table
    from wam4d.provenance import write_json_atomic

    cfg = ctx.cfg
    out, done = open_analysis(ctx, "similarity", "summary.json", resume=resume, overwrite=overwrite)
    if done is not None:
        return done
    blocks = list(range(len(ctx.policy.model.blocks)))
    tokens = load_window_tokens(ctx, blocks, max_windows=cfg.analysis_windows, t_flow=cfg.feature_t,
                                seed=cfg.seed)
    layers = {b: layer_similarity(tokens.h[b], tokens.z) for b in blocks}
    summary = {"model": ctx.model, "measure": "token-similarity-structure correlation",
               "source": tokens.source, "layers": layers}
    write_json_atomic(out / "summary.json", summary)
    root = out.parent
    models = {m: s for m, s in collect_models(root).items() if "layers" in s}
    series = {}
    rows = []
    for model, s in models.items():
        ls = sorted((int(b), v) for b, v in s["layers"].items())
        xs = [b for b, _ in ls]
        series[f"{model}: features"] = (xs, [v["absolute"] for _, v in ls])
        series[f"{model}: frame differences"] = (xs, [v["difference"] for _, v in ls])
        rows += [[model, b, f"{v['absolute']:.4f}", f"{v['difference']:.4f}"] for b, v in ls]
    line_plot(series, root / "similarity.png", xlabel="DiT block", ylabel="similarity to teacher",
              title="WAM vs teacher representations by layer")
    (root / "similarity.md").write_text("# Representation similarity to the teacher by layer\n\n"
                                        + markdown_table(["Model", "block", "features", "frame differences"],
                                                         rows))
    write_json_atomic(root / "similarity.json", {m: s["layers"] for m, s in models.items()})
    print((root / "similarity.md").read_text())
    return summary
