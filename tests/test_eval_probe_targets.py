"""Probe targets from trajectory fields, the position-only baselines and probes that can fail."""

import numpy as np
import pytest

from wam4d.analysis.probe_baselines import ProbeSet, chance, position_baselines
from wam4d.analysis.probe_targets import PROBE_KINDS, field_targets, landing
from wam4d.analysis.probes import ProbeSettings, run_probes
from wam4d.extract import bspline
from wam4d.extract.fields import TrajectoryField, query_grid, rays

SIZE, GRID, FOCAL, DEPTH = 32, (4, 4), 40.0, 2.0
K = np.array([[FOCAL, 0, (SIZE - 1) / 2], [0, FOCAL, (SIZE - 1) / 2], [0, 0, 1.0]])


def translating_field(shift_px: float, frames: int = 3, moving_camera: bool = False) -> TrajectoryField:
    """The whole scene moves ``shift_px`` pixels to the right over the clip (uniformly in time):
    the points move under a still camera, or they stand still and the camera moves left."""
    uv = query_grid(SIZE, SIZE, 4)
    times = bspline.clip_times(frames)
    step = np.array([shift_px * DEPTH / FOCAL, 0.0, 0.0])
    dense = np.linspace(0.0, 1.0, 9)
    control = np.zeros((frames, len(uv), bspline.NUM_CONTROL, 3))
    for s in range(frames):
        seen = rays(uv, K) * DEPTH  # the point under each query pixel, in camera s
        if moving_camera:
            path = np.repeat((seen - step * times[s])[:, None], len(dense), axis=1)
        else:
            path = seen[:, None] + (dense - times[s])[None, :, None] * step
        control[s] = bspline.fit(dense, path / DEPTH, smoothness=0.0)[0]
    cams = None
    if moving_camera:
        cams = np.tile(np.eye(4), (frames, 1, 1))
        cams[:, :3, 3] = times[:, None] * step
    q = len(uv)
    return TrajectoryField(times=times, query_uv=uv, image_size=(SIZE, SIZE), control=control.astype(np.float32),
                           confidence=np.ones((frames, q, bspline.NUM_CONTROL), np.float32),
                           valid=np.ones((frames, q), bool), visible=np.ones((frames, q, frames), bool),
                           tracks_uv=np.zeros((frames, q, frames, 2), np.float32), scale=DEPTH,
                           origin=np.zeros(3), metric=True, K=K, cam_from_first=cams)


@pytest.mark.parametrize("moving_camera", [False, True])
def test_targets_of_a_one_cell_translation_are_the_known_ones(moving_camera):
    fld = translating_field(9.0, moving_camera=moving_camera)
    out = field_targets([(fld, np.arange(3))], GRID)
    right = np.arange(16).reshape(4, 4)
    dest, f2f = out["dest"], out["f2f"]
    # first -> last frame (9 px = one cell and a bit): every point one cell to the right;
    # the right column leaves the image, is dropped and has no target
    for i in range(16):
        r, c = divmod(i, 4)
        if c == 3:
            assert not dest.keep[0, 0, i]
            continue
        assert dest.keep[0, 0, i] and dest.moving[0, 0, i]
        np.testing.assert_allclose(dest.dist[0, 0, i], np.eye(16)[right[r, c + 1]])
    assert dest.counts == {"points_valid": 64, "points_outside": 16, "sources_dropped": 4}
    # consecutive frames (4.5 px): of a cell's two point columns one stays, one moves on, so half
    # of every source's mass leaves its cell (the right column's moves out of the image): moving at
    # the default share (0.1), not at a share above one half
    assert f2f.dist.shape == (1, 2, 16, 16) and f2f.keep.all()
    interior = np.arange(16) % 4 != 3
    assert f2f.moving[0][:, interior].all() and not f2f.moving[0][:, ~interior].any()
    strict = field_targets([(fld, np.arange(3))], GRID, moving_share=0.6)["f2f"]
    assert not strict.moving.any() and strict.keep.all()
    for i in range(16):
        r, c = divmod(i, 4)
        want = np.eye(16)[i] if c == 3 else 0.5 * (np.eye(16)[i] + np.eye(16)[right[r, c + 1]])
        for pair in range(2):
            np.testing.assert_allclose(f2f.dist[0, pair, i], want, atol=1e-12)
    assert f2f.counts["points_outside"] == 2 * 8  # the last point column, in both pairs


def test_landing_drops_points_behind_the_camera_and_counts_them():
    uv = query_grid(SIZE, SIZE, 4).astype(np.float64)
    ok = np.ones(len(uv), bool)
    ok[:4] = False  # e.g. behind the camera: not counted
    dist, keep, moving, left = landing(uv, uv, ok, (SIZE, SIZE), GRID)
    np.testing.assert_allclose(dist[keep], np.eye(16)[keep])
    assert keep.all() and not moving.any() and left == 0


def test_oracle_positions_follow_its_tracks(tiny_clips):
    errors = []
    for _, fld in tiny_clips[:2]:
        for s in (0, fld.num_frames // 2):
            for d in range(fld.num_frames):
                uv, front = fld.image_positions(s, d)
                seen = fld.visible[s, :, d] & fld.valid[s] & front
                errors.append(np.linalg.norm(uv[seen] - fld.tracks_uv[s, seen, d], axis=-1))
    err = np.concatenate(errors)
    assert len(err) > 1000 and np.median(err) < 0.1 and np.percentile(err, 99) < 1.0  # pixels


def _probe_set(targets, kind="dest", motion=None):
    t = targets[kind]
    keep = t.keep
    cells = np.broadcast_to(np.arange(16), keep.shape)
    x = np.zeros((*keep.shape, 1), np.float32)
    return ProbeSet(x[keep], t.dist[keep], cells[keep], t.moving[keep])


def test_position_only_is_perfect_on_a_static_scene_and_not_on_a_moving_one():
    static = field_targets([(translating_field(0.0), np.arange(3))] * 2, GRID)
    right = field_targets([(translating_field(9.0), np.arange(3))] * 2, GRID)
    left = field_targets([(translating_field(-9.0), np.arange(3))] * 2, GRID)
    base = position_baselines(_probe_set(static), _probe_set(static), GRID)
    assert base["position_own"]["top1"] == 1.0 and base["position_prior"]["top1"] == 1.0
    assert base["position_prior"]["kl"] < 0.01 and base["position_own"]["moving"] is None
    # trained on scenes moving right, scored on scenes moving left
    moved = position_baselines(_probe_set(right), _probe_set(left), GRID)
    assert moved["position_own"]["top1"] < 1.0 and moved["position_prior"]["top1"] < 1.0
    assert moved["position_own"]["moving"]["top1"] == 0.0 and moved["position_own"]["sources"]["moving"] == 2 * 12
    assert moved["chance"]["top1"] == 1 / 16 and moved["chance"]["rank"] == 8.5
    assert moved["chance"]["ce"] == pytest.approx(np.log(16))
    uniform = chance(np.full((3, 16), 1 / 16), np.zeros(3, bool))
    assert uniform["kl"] == pytest.approx(0.0, abs=1e-12)


def test_a_probe_needs_motion_in_the_tokens_to_pass_on_moving_sources():
    rng = np.random.default_rng(0)
    fields = {+1: translating_field(9.0, frames=2), -1: translating_field(-9.0, frames=2)}

    def scene(windows):
        dirs = rng.choice([-1, 1], size=windows)
        targets = field_targets([(fields[d], np.arange(2)) for d in dirs], GRID)
        position = np.broadcast_to(np.eye(16), (windows, 2, 16, 16))
        motion = np.broadcast_to(dirs[:, None, None, None], (windows, 2, 16, 1)).astype(np.float64)
        return targets, np.concatenate([position, 0 * motion], -1), np.concatenate([position, motion], -1)

    (t_tr, pos_tr, mot_tr), (t_va, pos_va, mot_va) = scene(24), scene(12)
    settings = ProbeSettings(hidden=64, steps=200)
    blind = run_probes(pos_tr, t_tr, pos_va, t_va, settings, GRID)
    seeing = run_probes(mot_tr, t_tr, mot_va, t_va, settings, GRID)
    for kind in PROBE_KINDS:
        assert seeing["probes"][kind]["moving"]["top1"] == 1.0
        assert blind["probes"][kind]["moving"]["top1"] < 0.8
        prior = blind["baselines"]["position_prior"][kind]["moving"]["top1"]
        assert prior < 0.8 and seeing["probes"][kind]["moving"]["top1"] > prior


def test_the_target_form_follows_the_teacher():
    from wam4d.analysis.probe_targets import choose_form
    from wam4d.errors import Wam4dError

    assert choose_form("auto", "oracle") == choose_form("auto", "geometric") == "landing"
    assert choose_form("auto", "trace_anything") == choose_form("auto", "shuffled") == "cosine"
    assert choose_form("cosine", "oracle") == "cosine"
    with pytest.raises(Wam4dError, match="trajectory-field teacher"):
        choose_form("landing", "trace_anything")
