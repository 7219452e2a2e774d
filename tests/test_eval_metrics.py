"""Metrics with known answers: Wilson interval, progress score, PSNR/SSIM, probe metrics,
representation similarity and the probes themselves on synthetic features."""

import math

import numpy as np
import pytest

from wam4d.analysis.probe_baselines import distribution_metrics
from wam4d.analysis.probes import (
    PROBE_KINDS,
    ProbeSettings,
    correspondence,
    cosine_targets,
    run_probes,
)
from wam4d.analysis.similarity import layer_similarity
from wam4d.eval.metrics import (
    ProgressTracker,
    mean_psnr,
    psnr,
    ssim,
    summarize,
)
from wam4d.stats import rate_interval


def _closed_form_wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval written out (Wilson 1927), clipped to [0, 1]."""
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (0.0 if k == 0 else max(0.0, centre - half)), (1.0 if k == n else min(1.0, centre + half))


def test_success_interval_is_the_wilson_interval_of_wam4d_stats():
    for n in range(1, 41):
        for k in range(n + 1):
            s = summarize([{"success": i < k, "progress": 0.0, "length": 1} for i in range(n)])
            assert s["ci95"] == pytest.approx(_closed_form_wilson(k, n), abs=1e-12), (k, n)
            assert tuple(s["ci95"]) == rate_interval(k, n)
    assert summarize([{"success": False, "progress": 0, "length": 1}] * 10)["ci95"] == [
        0.0, pytest.approx(0.2775, abs=1e-4)]
    assert summarize([])["ci95"] == [0.0, 1.0]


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


def _frames(dataset, indices):
    import av

    video = next((dataset / "videos").rglob("*.mp4"))
    with av.open(str(video)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    return [frames[i] for i in indices]


def test_ssim_is_scikit_images_gaussian_ssim_on_real_frames(tiny_dataset):
    from skimage.metrics import structural_similarity

    def reference(a, b, **kw):
        return structural_similarity(a, b, gaussian_weights=True, sigma=1.5,
                                     use_sample_covariance=False, data_range=255, **kw)

    first, near, far = _frames(tiny_dataset, [0, 3, 40])
    rng = np.random.default_rng(0)
    noisy = np.clip(first + rng.normal(0, 12, first.shape), 0, 255).astype(np.uint8)
    pairs = [(first, near), (first, far), (first, noisy), (far[:64, 16:100], near[:64, 16:100])]
    values = []
    for a, b in pairs:
        values.append(ssim(a, b))
        assert values[-1] == pytest.approx(reference(a, b, channel_axis=-1), abs=1e-3)
        assert ssim(a[..., 1], b[..., 1]) == pytest.approx(reference(a[..., 1], b[..., 1]), abs=1e-3)
    assert len({round(v, 3) for v in values}) == len(values)  # the pairs differ: a real test
    with pytest.raises(ValueError, match="smaller than the 11 x 11 window"):
        ssim(first[:10], near[:10])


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
