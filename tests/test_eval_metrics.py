"""Metrics with known answers: Wilson interval, progress score, PSNR/SSIM, probe metrics,
representation similarity and the probes themselves on synthetic features."""

import math

import numpy as np
import pytest

from wam4d.eval.metrics import (
    ProgressTracker,
    distribution_metrics,
    mean_psnr,
    psnr,
    ssim,
    summarize,
    wilson_interval,
)
from wam4d.eval.probes import PROBE_KINDS, ProbeSettings, correspondence, cosine_targets, run_probes
from wam4d.eval.similarity import layer_similarity


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(5, 10)
    assert (lo, hi) == (pytest.approx(0.2366, abs=1e-4), pytest.approx(0.7634, abs=1e-4))
    lo, hi = wilson_interval(10, 10)
    assert hi == 1.0 and lo == pytest.approx(0.7225, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_progress_counts_subgoals_and_success_implies_all():
    t = ProgressTracker()
    for d in (1.0, 0.8, 0.7):
        t.update({"obj_to_target": d, "near_object": 0.0, "success": 0.0})
    assert t.reached == {"quarter": 2} and t.score == pytest.approx(0.2)
    t.update({"obj_to_target": 0.4, "near_object": 1.0, "success": 0.0})
    assert set(t.reached) == {"quarter", "half", "contact"} and t.score == pytest.approx(0.6)
    t.update({"obj_to_target": 0.3, "near_object": 0.0, "success": 1.0})
    assert t.success and t.score == 1.0 and t.reached["success"] == 4
    s = summarize([{"success": True, "progress": 1.0, "length": 10, "subgoals": t.reached},
                   {"success": False, "progress": 0.2, "length": 30, "subgoals": {"quarter": 1}}])
    assert s["success_rate"] == 0.5 and s["progress"] == pytest.approx(0.6) and s["mean_length"] == 20
    assert s["subgoal_rates"]["quarter"] == 1.0 and s["subgoal_rates"]["success"] == 0.5


def test_psnr_and_ssim_limits():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(32, 32, 3), dtype=np.uint8)
    assert psnr(img, img) == math.inf
    assert ssim(img, img) == pytest.approx(1.0, abs=1e-9)
    shifted = np.clip(img.astype(int) + 1, 0, 255).astype(np.uint8)
    mse = np.mean((shifted.astype(float) - img) ** 2)
    assert psnr(img, shifted) == pytest.approx(10 * math.log10(255**2 / mse))
    noisy = [np.clip(img + rng.normal(0, s, img.shape), 0, 255).astype(np.uint8) for s in (5, 20, 60)]
    scores = [ssim(img, n) for n in noisy]
    assert 1 > scores[0] > scores[1] > scores[2]
    assert psnr(img, noisy[0]) > psnr(img, noisy[2])
    assert mean_psnr([math.inf, 20.0]) == pytest.approx(60.0)
    with pytest.raises(ValueError):
        psnr(img, img[:16])


def test_distribution_metrics_known_answers():
    rng = np.random.default_rng(1)
    t = rng.dirichlet(np.ones(12), size=5)
    m = distribution_metrics(t, np.log(t))
    entropy = -(t * np.log(t)).sum(1).mean()
    assert m["kl"] == pytest.approx(0.0, abs=1e-9) and m["ce"] == pytest.approx(entropy)
    assert m["top1"] == 1.0 and m["rank"] == 1.0
    # the target's best candidate ranked last by the prediction
    onehot = np.eye(12)[[0, 1]]
    logits = np.zeros((2, 12))
    logits[:, 2:] = 1.0
    logits[0, 0] = -1.0
    m = distribution_metrics(onehot * 0.99 + 0.01 / 12, logits)
    assert m["rank"] == pytest.approx((12 + 11) / 2) and m["top10"] == 0.0 and m["top1"] == 0.0


def _moving_scene(windows, rng, frames=3, n=16, d=24):
    """Token i of frame f shows object (i - f) mod n: motion = a one-cell shift per frame.
    WAM tokens carry their position (one-hot) plus noise; teacher tokens show the object."""
    objects = rng.normal(size=(n, 32))
    z = np.stack([[objects[(np.arange(n) - f) % n] for f in range(frames)] for _ in range(windows)])
    h = np.concatenate([np.broadcast_to(np.eye(n), (windows, frames, n, n)),
                        0.1 * rng.normal(size=(windows, frames, n, d - n))], axis=-1)
    return h, z


def test_probes_recover_a_known_correspondence_and_fail_on_noise():
    rng = np.random.default_rng(0)
    h, z = _moving_scene(12, rng)
    hv, zv = _moving_scene(4, rng)
    target = correspondence(z[:, 0], z[:, 1], 0.05)
    assert np.all(target.argmax(-1) == (np.arange(16) + 1) % 16)  # the shift, as constructed
    settings = ProbeSettings(hidden=64, steps=150)

    def targets(z):
        return {k: cosine_targets(z, k, 0.05) for k in PROBE_KINDS}

    good = run_probes(h, targets(z), hv, targets(zv), settings)["probes"]
    for kind in ("f2f", "dest"):
        assert good[kind]["top1"] == 1.0 and good[kind]["rank"] == 1.0 and good[kind]["kl"] < 0.05
    noise = run_probes(rng.normal(size=h.shape), targets(z), rng.normal(size=hv.shape), targets(zv),
                       settings)["probes"]
    for kind in ("f2f", "dest"):
        assert noise[kind]["top1"] < 0.4 and noise[kind]["rank"] > 3 and noise[kind]["kl"] > 1.0


def test_similarity_separates_absolute_from_difference_alignment():
    rng = np.random.default_rng(0)
    w, f, n = 4, 3, 16
    motion = rng.normal(size=(w, f, n, 8))
    rot = np.linalg.qr(rng.normal(size=(12, 12)))[0][:8]
    same = layer_similarity(motion, 3.0 * motion @ rot)  # a rotated, scaled copy
    assert same["absolute"] == pytest.approx(1.0) and same["difference"] == pytest.approx(1.0)
    # unrelated static content per model, shared motion: only the differences agree
    h = 10 * rng.normal(size=(1, 1, n, 8)) + motion
    z = 10 * rng.normal(size=(1, 1, n, 12)) + motion @ rot
    sim = layer_similarity(h, z)
    assert sim["difference"] == pytest.approx(1.0) and abs(sim["absolute"]) < 0.3
    unrelated = layer_similarity(motion, rng.normal(size=(w, f, n, 12)))
    assert abs(unrelated["absolute"]) < 0.15 and abs(unrelated["difference"]) < 0.15
