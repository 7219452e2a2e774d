"""The clamped cubic B-spline of trajectory fields, against hand-computed values."""

import numpy as np
import pytest

from wam4d.extract import bspline


def test_knots_and_control_count():
    assert bspline.NUM_CONTROL == 10
    assert np.allclose(bspline.KNOTS, [0, 0, 0, 0, 1 / 3, 1 / 3, 1 / 3, 2 / 3, 2 / 3, 2 / 3, 1, 1, 1, 1])


def test_partition_of_unity_and_non_negative():
    b = bspline.basis(np.linspace(0, 1, 101))
    assert b.shape == (101, 10)
    assert np.allclose(b.sum(1), 1.0)
    assert (b >= -1e-12).all()


@pytest.mark.parametrize("t, k", [(0.0, 0), (1 / 3, 3), (2 / 3, 6), (1.0, 9)])
def test_interpolates_segment_ends(t, k):
    row = bspline.basis(t)[0]
    expected = np.zeros(10)
    expected[k] = 1.0
    assert np.allclose(row, expected)


def test_segment_midpoints_are_bernstein():
    # t = 1/6 is u = 1/2 of the first Bezier segment: (1-u)^3, 3u(1-u)^2, 3u^2(1-u), u^3 = 1/8, 3/8, 3/8, 1/8
    assert np.allclose(bspline.basis(1 / 6)[0, :4], [0.125, 0.375, 0.375, 0.125])
    # t = 5/6 is u = 1/2 of the last segment (control points 6..9)
    assert np.allclose(bspline.basis(5 / 6)[0, 6:], [0.125, 0.375, 0.375, 0.125])
    # t = 0.4 is u = 0.2 of the middle segment
    u = 0.2
    assert np.allclose(bspline.basis(0.4)[0, 3:7], [(1 - u) ** 3, 3 * u * (1 - u) ** 2, 3 * u**2 * (1 - u), u**3])


def test_time_outside_the_clip_is_refused():
    with pytest.raises(ValueError, match="outside"):
        bspline.basis(1.5)


def test_exact_recovery_of_a_cubic_trajectory():
    t = bspline.clip_times(24)
    traj = np.stack([1 + 2 * t - 3 * t**2 + 0.5 * t**3, t**2, -t], -1)
    ctrl, conf = bspline.fit(t, traj, smoothness=0.0)
    assert ctrl.shape == (10, 3)
    s = np.linspace(0, 1, 57)  # also between the fitted samples
    truth = np.stack([1 + 2 * s - 3 * s**2 + 0.5 * s**3, s**2, -s], -1)
    assert np.abs(bspline.evaluate(ctrl, s) - truth).max() < 1e-6
    assert (conf >= 1).all()


def test_static_points_give_identical_control_points():
    t = bspline.clip_times(16)
    p = np.array([0.3, -0.2, 1.1])
    ctrl, _ = bspline.fit(t, np.broadcast_to(p, (16, 3)))
    assert np.allclose(ctrl, p, atol=1e-7)


def test_weights_drop_observations_and_set_confidence():
    t = bspline.clip_times(20)
    clean = np.stack([t, 2 * t, np.ones_like(t)], -1)
    corrupt = clean.copy()
    corrupt[5] = 100.0  # an outlier observation ...
    w = np.ones(20)
    w[5] = 0.0  # ... with zero weight is ignored
    ctrl, conf = bspline.fit(t, corrupt[None], w[None], smoothness=0.0)
    assert np.allclose(bspline.evaluate(ctrl[0], t), clean, atol=1e-6)
    full_ctrl, full_conf = bspline.fit(t, clean[None], np.ones((1, 20)), smoothness=0.0)
    assert np.allclose(full_conf - conf, bspline.basis(t)[5])  # the dropped sample's support


def test_unobserved_segment_is_bridged_by_the_smoothness_penalty():
    t = bspline.clip_times(30)
    line = np.stack([t, -t, 0.5 * t], -1)
    w = (t < 0.3).astype(float)  # only the first segment observed
    ctrl, _ = bspline.fit(t, line[None], w[None], smoothness=1e-3)
    assert np.isfinite(ctrl).all()
    # a straight line is what the second-difference penalty extrapolates
    assert np.abs(bspline.evaluate(ctrl[0], t) - line).max() < 1e-3


def test_batched_fit_matches_single():
    rng = np.random.default_rng(0)
    t = bspline.clip_times(12)
    pts = rng.normal(size=(3, 5, 12, 3))
    w = (rng.random((3, 5, 12)) > 0.2).astype(float)
    ctrl, conf = bspline.fit(t, pts, w)
    assert ctrl.shape == (3, 5, 10, 3) and conf.shape == (3, 5, 10)
    one, _ = bspline.fit(t, pts[2, 4][None], w[2, 4][None])
    assert np.allclose(one[0], ctrl[2, 4])
