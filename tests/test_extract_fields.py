"""Per-token features of trajectory fields: layout, pooling, invalid points, the three requirements."""

import numpy as np
from fixtures_extract import destination_hits, token_motion

from wam4d.extract import bspline
from wam4d.extract.fields import TrajectoryField, query_grid, token_features, token_index

FREQS = (3.0, 10.0)
CODE = 24 * len(FREQS)


def test_query_grid_nests_in_the_token_grid():
    uv = query_grid(128, 96, 4)
    assert uv.shape == (32 * 24, 2)
    assert uv[0].tolist() == [2, 2] and uv[-1].tolist() == [94, 126]
    counts = np.bincount(token_index(uv, 16, 96))
    assert len(counts) == 8 * 6 and (counts == 16).all()


def _hand_field() -> TrajectoryField:
    """16 x 16 px, patch 8 (4 tokens), stride 4 (4 points per token), 3 frames.

    Token 0's points move by (0.1, 0, 0) over the clip; the others stand still.
    Token 3's points have no trajectory (no depth). One point of token 1 is
    hidden in one of the three frames.
    """
    n, uv = 3, query_grid(16, 16, 4)
    tok = token_index(uv, 8, 16)
    base = np.stack([uv[:, 0] / 16.0, uv[:, 1] / 16.0, np.ones(len(uv))], -1)  # [Q, 3]
    s = np.linspace(0, 1, bspline.NUM_CONTROL)[:, None]
    move = np.where((tok == 0)[:, None, None], s * np.array([0.1, 0.0, 0.0]), 0.0)  # [Q, K, 3]
    control = np.broadcast_to(base[:, None] + move, (n, len(uv), bspline.NUM_CONTROL, 3)).copy()
    valid = np.broadcast_to(tok != 3, (n, len(uv))).copy()
    visible = np.ones((n, len(uv), n), bool)
    visible[:, np.flatnonzero(tok == 1)[0], 2] = False
    return TrajectoryField(times=bspline.clip_times(n), query_uv=uv, image_size=(16, 16),
                           control=control, confidence=np.full((n, len(uv), 10), np.e),
                           valid=valid, visible=visible, tracks_uv=np.zeros((n, len(uv), n, 2)),
                           scale=1.0, origin=np.zeros(3), metric=True)


def test_feature_layout_on_a_hand_built_field():
    fld = _hand_field()
    f = token_features(fld, 8, FREQS)
    assert f.shape == (3, 4, CODE + 8) and f.dtype == np.float32
    disp, path, spread = f[..., CODE:CODE + 3], f[..., CODE + 3], f[..., CODE + 4]
    logconf, occl, frac = f[..., CODE + 5], f[..., CODE + 6], f[..., CODE + 7]
    assert np.allclose(disp[:, 0], [0.1, 0, 0], atol=1e-6) and np.allclose(disp[:, 1:3], 0)
    assert np.allclose(path[:, 0], 0.1, atol=1e-6) and np.allclose(path[:, 1:3], 0, atol=1e-7)
    assert np.allclose(logconf[:, :3], 1.0)
    assert np.allclose(occl[:, 1], 1 / 3 / 4) and np.allclose(occl[:, [0, 2]], 0)
    assert np.allclose(frac[:, :3], 1.0) and np.allclose(frac[:, 3], 0.0)
    assert np.allclose(f[:, 3], 0.0)  # a token without trajectories is all zeros
    # token 2 (bottom left) has points at x in {2, 6}/16, y in {10, 14}/16, z = 1
    assert np.allclose(spread[:, 2], np.sqrt(2) * 2 / 16, atol=1e-6)
    x = np.array([2, 6, 2, 6]) / 16.0
    want_sin_x = np.mean(np.sin(x * FREQS[0]))  # time 0, axis x, first frequency
    assert np.allclose(f[:, 2, 0], want_sin_x, atol=1e-6)
    want_cos_z = np.cos(1.0 * FREQS[1])  # time 0, axis z, second frequency: the last of the block
    assert np.allclose(f[:, 2, 11], want_cos_z, atol=1e-6)


def test_static_region_tokens_do_not_change(tiny_clips):
    from wam4d.extract.oracle import OracleTeacher

    teacher = OracleTeacher.from_args({})
    checked = 0
    for _, fld in tiny_clips:
        static, _ = token_motion(fld)
        feats = token_features(fld, teacher.config.patch, teacher.config.freqs)
        change = np.abs(np.diff(feats[:, static], axis=0)).max() if static.any() else 0.0
        assert change < 1e-5
        checked += int(static.sum())
    assert checked > 100  # most of the view is static scenery


def test_moving_object_tokens_change(tiny_clips):
    changes = []
    for _, fld in tiny_clips:
        _, moving = token_motion(fld)
        feats = token_features(fld, 16, FREQS)
        step = np.linalg.norm(np.diff(feats[:, moving], axis=0), axis=-1)  # [F-1, moving tokens]
        changes.extend(step.sum(0).tolist())
    assert len(changes) >= 10
    assert min(changes) > 1e-3  # every moving token changes over its clip


def test_same_physical_points_first_and_last_frame_are_most_similar(tiny_clips):
    hits = sources = 0
    for _, fld in tiny_clips:
        h, s = destination_hits(fld, token_features(fld, 16, FREQS))
        hits, sources = hits + h, sources + s
    assert sources >= 8
    assert hits >= 0.8 * sources


def test_point_level_destinations_with_one_point_per_token(tiny_clips):
    """With one query point per token, a moving visible point's most similar last-frame token is
    within one grid step of where the point ends up."""
    near = total = 0
    for _, fld in tiny_clips[:4]:
        feats = token_features(fld, 4, FREQS)  # patch = query stride: a token per point
        unit = feats / (np.linalg.norm(feats, axis=-1, keepdims=True) + 1e-12)
        pos = fld.positions()
        moving = np.linalg.norm(pos[0] - pos[0, :, :1], axis=-1).max(-1) > 0.02
        sel = np.flatnonzero(moving & fld.visible[0, :, -1] & fld.valid[0])
        best = (unit[0, sel] @ unit[-1].T).argmax(1)
        gap = np.abs(fld.query_uv[best] - fld.tracks_uv[0, sel, -1]).max(-1)
        near += int((gap <= 4 * 1.5).sum())
        total += len(sel)
    assert total >= 20
    assert near >= 0.8 * total
