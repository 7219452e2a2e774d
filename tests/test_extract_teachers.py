"""The oracle, geometric and random teachers: accuracy against the oracle, options, errors."""

import numpy as np
import pytest
from fixtures_extract import destination_hits, token_motion

from wam4d.bench.teacher_accuracy import compare, static_field
from wam4d.configtools import ConfigError
from wam4d.errors import Wam4dError
from wam4d.extract import TEACHERS
from wam4d.extract.fields import token_features
from wam4d.extract.geometric import GeometricTeacher
from wam4d.extract.oracle import OracleTeacher
from wam4d.extract.random_teacher import RandomTeacher
from wam4d.extract.teacher import Clip
from wam4d.store.geometry import ClipGeometry


@pytest.fixture(scope="module")
def geometric_fields(tiny_clips):
    teacher = GeometricTeacher.from_args({"depth": "sidecar"})
    return [teacher.field(clip) for clip, _ in tiny_clips]


def _pooled(results: list[dict], key: str) -> dict[str, float]:
    """Count-weighted mean of per-clip medians and p90s (a summary over clips)."""
    items = [r[key] for r in results if r[key]["count"]]
    total = sum(r["count"] for r in items)
    return {s: sum(r[s] * r["count"] for r in items) / total for s in ("median", "p90")}


def test_geometric_is_close_to_the_oracle_and_beats_a_static_field(tiny_clips, geometric_fields):
    geo = [compare(est, ref) for est, (_, ref) in zip(geometric_fields, tiny_clips, strict=True)]
    still = [compare(static_field(ref), ref) for _, ref in tiny_clips]
    assert all(0.0 < r["moving_fraction"] < 0.5 for r in geo)
    g_all, g_mov = _pooled(geo, "epe3d_all"), _pooled(geo, "epe3d_moving")
    s_mov = _pooled(still, "epe3d_moving")
    # scene units: the first frame's mean camera distance (about 2 m here)
    assert g_all["median"] < 0.005 and g_all["p90"] < 0.03
    assert g_mov["median"] < 0.7 * s_mov["median"]
    assert g_mov["p90"] < s_mov["p90"]
    g2, s2 = _pooled(geo, "track2d_moving"), _pooled(still, "track2d_moving")
    assert g2["median"] < 0.7 * s2["median"] and g2["median"] < 3.0  # pixels at 128 px


def test_geometric_features_meet_the_requirements_approximately(tiny_clips, geometric_fields):
    teacher = GeometricTeacher.from_args({"depth": "sidecar"})
    still, moving, hits, sources = [], [], 0, 0
    for est, (_, ref) in zip(geometric_fields, tiny_clips, strict=True):
        feats = token_features(est, 16, teacher.config.freqs)
        s_mask, m_mask = token_motion(ref)
        step = np.linalg.norm(np.diff(feats, axis=0), axis=-1)
        still += step[:, s_mask].ravel().tolist()
        moving += step[:, m_mask].ravel().tolist()
        h, s = destination_hits(ref, feats)
        hits, sources = hits + h, sources + s
    assert np.mean(still) < 0.1 * np.mean(moving)
    assert np.median(still) == 0.0  # flow is gated to zero where nothing changes
    assert hits >= 0.8 * sources


def _moving_camera_clip(frames: int = 14) -> Clip:
    """A reach-v3 clip rendered while the corner3 camera slides sideways and up."""
    import mujoco

    from wam4d.envs.metaworld import MetaWorldTask

    task = MetaWorldTask("reach-v3", 128, ("corner3",))
    try:
        obs = task.reset(3)
        expert = task.expert()
        cam = task.model.camera("corner3").id
        start = task.model.cam_pos[cam].copy()
        rec: dict[str, list] = {k: [] for k in ("rgb", "depth", "seg", "T", "pos", "quat")}
        for i in range(frames):
            task.model.cam_pos[cam] = start + i * np.array([0.006, -0.004, 0.003])
            mujoco.mj_forward(task.model, task.env.data)
            rec["rgb"].append(task.render("corner3"))
            rec["depth"].append(task.render_depth("corner3"))
            rec["seg"].append(task.render_segmentation("corner3"))
            geom = task.camera_geometry("corner3")
            rec["T"].append(geom.T_world_cam)
            pos, quat = task.body_poses()
            rec["pos"].append(pos)
            rec["quat"].append(quat)
            obs, _, _ = task.step(expert.get_action(obs))
    finally:
        task.close()
    g = ClipGeometry(depth=np.stack(rec["depth"]), segmentation=np.stack(rec["seg"]), K=geom.K,
                     T_world_cam=np.stack(rec["T"]), body_pos=np.stack(rec["pos"]),
                     body_quat=np.stack(rec["quat"]))
    return Clip(episode=0, camera="corner3", frame_ids=np.arange(frames), frames=np.stack(rec["rgb"]),
                geometry=g)


def test_moving_camera_poses_keep_trajectories_in_first_frame_coordinates():
    clip = _moving_camera_clip()
    ref = OracleTeacher.from_args({}).field(clip)
    est = GeometricTeacher.from_args({"depth": "sidecar"}).field(clip)
    fixed = GeometricTeacher.from_args({"depth": "sidecar", "camera_motion": "static"}).field(clip)
    e, f = compare(est, ref)["epe3d_all"], compare(fixed, ref)["epe3d_all"]
    assert e["median"] < 0.5 * f["median"]
    assert e["median"] < 0.015


def test_depth_source_is_resolved_and_recorded(tiny_clips):
    auto = GeometricTeacher.from_args({})
    with_depth = auto.resolve(has_geometry=True)
    without = auto.resolve(has_geometry=False)
    assert with_depth.needs_geometry and not without.needs_geometry
    assert with_depth.fingerprint()["field_space"] == "camera_3d"
    assert without.fingerprint()["field_space"] == "image_plane"
    assert without.fingerprint()["depth_source"] == "none"
    clip, ref = tiny_clips[0]
    plane = without.field(Clip(clip.episode, clip.camera, clip.frame_ids, clip.frames, None))
    assert not plane.metric and np.allclose(plane.control[..., 2], 0.0)
    # the image-plane field tracks the same 2D motion
    track = compare(plane, ref)["track2d_moving"]
    assert track["median"] < 3.0
    feats = without.encode(Clip(clip.episode, clip.camera, clip.frame_ids, clip.frames, None))
    assert feats["trajectory"].shape == (len(clip), 64, 56) and np.isfinite(feats["trajectory"]).all()


def test_teachers_that_need_depth_say_so(tiny_clips):
    clip, _ = tiny_clips[0]
    bare = Clip(clip.episode, clip.camera, clip.frame_ids, clip.frames, None)
    with pytest.raises(Wam4dError, match="oracle.*no geometry sidecar"):
        OracleTeacher.from_args({}).encode(bare)
    with pytest.raises(Wam4dError, match="geometric.*has no depth.*depth: none"):
        GeometricTeacher.from_args({"depth": "sidecar"}).encode(bare)


def test_field_teacher_options_are_checked():
    with pytest.raises(ConfigError, match="query_stride: 5 must divide patch 16"):
        GeometricTeacher.from_args({"query_stride": 5})
    with pytest.raises(ConfigError, match="teacher geometric.*unknown key.*camera_move"):
        GeometricTeacher.from_args({"camera_move": "static"})
    with pytest.raises(Wam4dError, match="not a multiple of patch 16"):
        OracleTeacher.from_args({}).grid(100, 128)
    assert OracleTeacher.from_args({"patch": 8, "query_stride": 2}).grid(128, 64) == (16, 8)


def test_registry_and_fingerprints():
    assert {"oracle", "geometric", "random", "trace_anything"} <= set(TEACHERS.names())
    assert TEACHERS.get("geometric") is GeometricTeacher
    a = GeometricTeacher.from_args({"depth": "sidecar"}).fingerprint()
    b = GeometricTeacher.from_args({"depth": "sidecar", "freqs": [2.0, 7.0]}).fingerprint()
    assert a["name"] == "geometric" and a != b and "opencv" in a["libraries"]
    assert OracleTeacher.from_args({}).feature_dims() == {"trajectory": 56}


def test_random_teacher_is_deterministic_and_seeded(tiny_clips):
    clip, _ = tiny_clips[0]
    a = RandomTeacher.from_args({"dim": 8}).encode(clip)["random"]
    b = RandomTeacher.from_args({"dim": 8}).encode(clip)["random"]
    c = RandomTeacher.from_args({"dim": 8, "seed": 1}).encode(clip)["random"]
    assert a.shape == (len(clip), 64, 8) and a.dtype == np.float32
    assert np.array_equal(a, b) and not np.allclose(a, c)


def test_bilinear_sampling_takes_more_points_than_one_remap_call():
    """A whole episode's tracks exceed cv2.remap's SHRT_MAX rows; the samples are the same as
    when taken in pieces small enough for one call each, and match the pixel values exactly at
    pixel centres."""
    import numpy as np

    from wam4d.extract.geometric import REMAP_ROWS, sample

    rng = np.random.default_rng(0)
    image = rng.random((16, 24, 3), dtype=np.float32)
    uv = rng.uniform(0, 20, size=(3, REMAP_ROWS, 2)).astype(np.float32)  # 96,000 points
    got = sample(image, uv)
    assert got.shape == (3, REMAP_ROWS, 3)
    pieces = np.stack([sample(image, uv[k]) for k in range(3)])
    np.testing.assert_array_equal(got, pieces)
    grid = np.stack(np.meshgrid(np.arange(24), np.arange(16)), -1).astype(np.float32)
    np.testing.assert_allclose(sample(image, grid), image, atol=1e-6)
