"""Stage 0: scripted Meta-World demos written as a LeRobotDataset plus sidecar."""

import json
import os
import shutil

import numpy as np
import pytest
from fixtures_collect import TINY_TASKS, tiny_collect_config

from wam4d.cli.commands import main
from wam4d.config import CollectConfig
from wam4d.errors import Wam4dError
from wam4d.store import dataset_id
from wam4d.store.dataset_meta import read_collect_provenance
from wam4d.store.sidecar import Sidecar

CAM = "observation.images.corner3"


def open_dataset(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("wam4d/metaworld", root=root, video_backend="pyav")


def test_dataset_reopens_with_lerobot_and_decodes(tiny_dataset):
    ds = open_dataset(tiny_dataset)
    assert ds.meta.total_episodes == 4
    assert ds.fps == 80
    item = ds[0]
    assert tuple(item[CAM].shape) == (3, 128, 128)
    assert float(item[CAM].max()) > 0.2  # a real image, not a black frame
    assert tuple(item["observation.state"].shape) == (8,)
    assert tuple(item["privileged.environment_state"].shape) == (39,)
    assert tuple(item["action"].shape) == (4,)
    assert item["task"] == "reach the goal position"
    prov = read_collect_provenance(tiny_dataset)
    assert [e["task"] for e in prov["episodes"]] == [t for t in TINY_TASKS for _ in range(2)]
    assert {t: len(s) for t, s in prov["demo_seeds"].items()} == {t: 2 for t in TINY_TASKS}
    assert prov["environment"]["packages"]["metaworld"] == "3.1.1"


def test_state_is_proprioception_only(tiny_dataset):
    ds = open_dataset(tiny_dataset)
    item = ds[5]
    state, env_state = item["observation.state"].numpy(), item["privileged.environment_state"].numpy()
    np.testing.assert_allclose(state[:4], env_state[:4], atol=1e-6)  # hand xyz + gripper
    np.testing.assert_allclose(state[4:], env_state[18:22], atol=1e-6)  # previous hand + gripper
    goal = env_state[36:39]
    assert not np.isclose(state[:, None], goal[None, :], atol=1e-6).any()


def test_sidecar_matches_dataset_frames(tiny_dataset):
    ds = open_dataset(tiny_dataset)
    side = Sidecar.open(tiny_dataset / "geometry.zarr")
    assert side.episode_indices() == [0, 1, 2, 3]
    prov = read_collect_provenance(tiny_dataset)
    for ep in range(4):
        geo = side.episode(ep)
        n = ds.meta.episodes[ep]["length"]
        assert geo.length == n == prov["episodes"][ep]["length"]
        cam = geo.cameras["corner3"]
        assert cam.depth.shape == (n, 128, 128) and cam.segmentation.shape == (n, 128, 128)
        assert cam.T_world_cam.shape == (n, 4, 4) and geo.body_pos.shape[0] == n
        assert geo.seed == prov["episodes"][ep]["seed"]


def test_depth_unprojects_onto_the_table(tiny_dataset):
    side = Sidecar.open(tiny_dataset / "geometry.zarr")
    geo = side.episode(0)
    cam = geo.cameras["corner3"]
    table = side.body_names.index("tablelink")
    depth, seg, K, T = cam.depth[0], cam.segmentation[0], cam.K, cam.T_world_cam[0]
    v, u = np.nonzero(seg == table)
    z = depth[v, u]
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z, np.ones_like(z)], 1)
    world = pts @ T.T
    top = world[:, 2] > -0.05  # the table top (not its sides)
    assert top.mean() > 0.5
    assert abs(np.median(world[top, 2])) < 0.01  # the table top is the plane z = 0


def test_same_seed_same_episode_different_seed_different_scene():
    from wam4d.collect.metaworld import record
    from wam4d.envs.metaworld import MetaWorldTask

    cfg = CollectConfig(tasks=("push-v3",), horizon=12, sidecar=False, image_size=64)
    task = MetaWorldTask("push-v3", 64, ("corner3",))
    try:
        a, b, c = (record(task, s, cfg) for s in (7, 7, 8))
    finally:
        task.close()
    np.testing.assert_array_equal(np.stack(a.columns["action"]), np.stack(b.columns["action"]))
    np.testing.assert_array_equal(np.stack(a.images["corner3"]), np.stack(b.images["corner3"]))
    env = "privileged.environment_state"
    obj_a, obj_c = a.columns[env][0][4:7], c.columns[env][0][4:7]
    assert np.linalg.norm(obj_a - obj_c) > 1e-3


def test_images_are_upright_rotations():
    """The upright image is the raw render rotated by 180 degrees (not mirrored)."""
    from wam4d.envs.metaworld import MetaWorldTask

    task = MetaWorldTask("reach-v3", 64, ("corner3",))
    try:
        task.reset(0)
        upright = task.render("corner3")
        r = task.renderer
        r.update_scene(task.env.data, camera="corner3")
        raw = r.render()
    finally:
        task.close()
    np.testing.assert_array_equal(upright, raw[::-1, ::-1])


def test_existing_output_is_refused(tiny_dataset):
    with pytest.raises(Wam4dError, match="--resume.*--overwrite"):
        from wam4d.collect.job import collect

        collect(tiny_collect_config(tiny_dataset))


def test_unknown_task_lists_tasks(tmp_path, capsys):
    code = main(["collect", f"--collect.output={tmp_path / 'x'}", "--collect.tasks=[reech-v3]"])
    assert code == 2
    err = capsys.readouterr().err
    assert "unknown Meta-World task(s) reech-v3" in err and "reach-v3" in err


def test_resume_after_interruption_equals_uninterrupted(tiny_dataset, tmp_path):
    """A run that died after one episode resumes to the same dataset, nothing duplicated."""
    from wam4d.collect.job import collect

    out = tmp_path / "dataset"
    parts = tmp_path / "dataset.parts"
    shutil.copytree(tiny_dataset.with_name("dataset.parts"), parts)
    for slot in ("slot_000001", "slot_000002", "slot_000003"):
        shutil.rmtree(parts / slot)  # never finished before the "kill"
    collect(tiny_collect_config(out), resume=True)
    ref, new = open_dataset(tiny_dataset), open_dataset(out)
    assert new.meta.total_episodes == ref.meta.total_episodes == 4
    assert new.meta.total_frames == ref.meta.total_frames
    ref_actions = np.stack([ref.hf_dataset[i]["action"] for i in range(len(ref.hf_dataset))])
    new_actions = np.stack([new.hf_dataset[i]["action"] for i in range(len(new.hf_dataset))])
    np.testing.assert_array_equal(ref_actions, new_actions)
    a = json.loads((tiny_dataset / "meta/wam4d_collect.json").read_text())["episodes"]
    b = json.loads((out / "meta/wam4d_collect.json").read_text())["episodes"]
    assert a == b
    # the same dataset down to its bytes: caches of the first one are valid for the second
    assert dataset_id.identity(out)["digest"] == dataset_id.identity(tiny_dataset)["digest"]


def test_resume_refuses_parts_that_started_in_other_scenes(tiny_dataset, tmp_path):
    """Parts whose episodes started elsewhere (e.g. LIBERO's fixed scenes, before demonstrations
    moved to sampled ones) are not mixed into one dataset that records a single demo_scenes."""
    from wam4d.collect.job import _check_recorded, collect

    parts = tmp_path / "dataset.parts"
    shutil.copytree(tiny_dataset.with_name("dataset.parts"), parts)
    recorded = json.loads((parts / "collect_config.json").read_text())
    assert recorded["demo_scenes"] == "seeded"
    assert "state_convention" not in recorded  # Meta-World's is what it always was
    (parts / "collect_config.json").write_text(json.dumps({**recorded, "demo_scenes": "init"}))
    before = sorted(p.name for p in parts.iterdir())
    with pytest.raises(Wam4dError, match="episodes have demo_scenes 'init' and new ones would have 'seeded'"):
        collect(tiny_collect_config(tmp_path / "dataset"), resume=True)
    assert sorted(p.name for p in parts.iterdir()) == before  # nothing removed or added
    assert not (tmp_path / "dataset").exists()
    # parts recorded before the fields existed: Meta-World's were seeded, LIBERO's the fixed
    # scenes, with the quaternion flipped to w >= 0
    mw = {"benchmark": "metaworld", "demo_scenes": "seeded"}
    _check_recorded(parts, {"benchmark": "metaworld"}, mw)
    new_libero = {"benchmark": "libero", "demo_scenes": "sampled",
                  "state_convention": "robosuite-axis-angle"}
    with pytest.raises(Wam4dError, match="does not record demo_scenes"):
        _check_recorded(parts, {"benchmark": "libero"}, new_libero)
    with pytest.raises(Wam4dError, match="does not record state_convention .*'w-positive-axis-angle'"):
        _check_recorded(parts, {"benchmark": "libero", "demo_scenes": "sampled"}, new_libero)
    _check_recorded(parts, new_libero, new_libero)


def test_collect_records_a_content_identity(tiny_dataset, tmp_path):
    record = json.loads((tiny_dataset / dataset_id.IDENTITY_FILE).read_text())
    assert read_collect_provenance(tiny_dataset)["identity"] == dataset_id.summary(record)
    assert dataset_id.compute(tiny_dataset)["digest"] == record["digest"]  # everything re-hashed
    files = set(record["files"])
    assert {"meta/info.json", "data/chunk-000/file-000.parquet",
            f"videos/{CAM}/chunk-000/file-000.mp4"} <= files
    assert not any(f.startswith("meta/wam4d_") for f in files)
    assert "geometry.zarr/episode_000000/corner3/depth/zarr.json" in files  # the teachers read it
    copy = tmp_path / "dataset"
    shutil.copytree(tiny_dataset, copy)
    assert dataset_id.identity(copy)["digest"] == record["digest"]  # the same dataset elsewhere
    os.utime(copy / "meta/info.json", ns=(1, 1))  # touched, same bytes: re-hashed, same identity
    assert dataset_id.identity(copy)["digest"] == record["digest"]
    parquet = copy / "data/chunk-000/file-000.parquet"
    raw = bytearray(parquet.read_bytes())
    raw[len(raw) // 2] ^= 1  # one bit of the frame table
    parquet.write_bytes(bytes(raw))
    assert dataset_id.identity(copy)["digest"] != record["digest"]


def _decoded_frames(root):
    """Every frame of CAM as lerobot decodes it for training: float [n, 3, H, W] in [0, 1], with episodes."""
    ds = open_dataset(root)
    items = [ds[i] for i in range(len(ds))]
    frames = np.stack([it[CAM].numpy() for it in items]).astype(np.float64)
    return frames, np.array([int(it["episode_index"]) for it in items])


def _assert_image_stats(root):
    """stats.json, lerobot's metadata loader and the per-episode parts agree with the decoded frames."""
    import pyarrow.parquet as pq
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    frames, eps = _decoded_frames(root)
    direct = {"mean": frames.mean((0, 2, 3)), "std": frames.std((0, 2, 3)),
              "min": frames.min((0, 2, 3)), "max": frames.max((0, 2, 3))}
    assert (direct["std"] > 0.1).all()  # lerobot 0.4.4's uint8 stats said ~0.005
    written = json.loads((root / "meta/stats.json").read_text())[CAM]
    loaded = LeRobotDatasetMetadata("wam4d/metaworld", root=root).stats[CAM]
    for name, value in direct.items():
        assert np.asarray(written[name]).shape == (3, 1, 1)
        np.testing.assert_allclose(np.asarray(written[name]).ravel(), value, atol=1e-3, err_msg=name)
        np.testing.assert_array_equal(loaded[name], np.asarray(written[name]))
    assert written["count"] == [len(frames)]
    pixels = frames.transpose(1, 0, 2, 3).reshape(3, -1)
    for q in (1, 10, 50, 90, 99):  # levels: within one step of numpy's interpolated quantile
        np.testing.assert_allclose(np.asarray(written[f"q{q:02d}"]).ravel(),
                                   np.quantile(pixels, q / 100, axis=1), atol=1 / 255 + 1e-9, err_msg=f"q{q}")
    table = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    for row, ep in enumerate(table.column("episode_index").to_pylist()):
        mine = frames[eps == ep]
        for name, value in (("mean", mine.mean((0, 2, 3))), ("std", mine.std((0, 2, 3)))):
            part = np.asarray(table.column(f"stats/{CAM}/{name}")[row].as_py())
            np.testing.assert_allclose(part.ravel(), value, atol=1e-3, err_msg=f"episode {ep} {name}")
        assert table.column(f"stats/{CAM}/count")[row].as_py() == [len(mine)]


def test_image_stats_are_float_stats_of_the_decoded_video_frames(tiny_dataset):
    _assert_image_stats(tiny_dataset)


def test_image_stats_of_png_frames(tmp_path):
    from wam4d.collect.job import collect

    out = tmp_path / "dataset"
    collect(tiny_collect_config(out, tasks=("reach-v3",), episodes_per_task=2, image_size=64, codec="png",
                                sidecar=False, workers=1))
    _assert_image_stats(out)


def _reencode(video, codec: str) -> None:
    """Decode ``video`` and write its frames again with encoder ``codec`` (what lerobot's
    dataset tools do with libsvtav1), in place."""
    import av

    with av.open(str(video)) as src:
        stream = src.streams.video[0]
        rate = stream.average_rate
        frames = [f.to_ndarray(format="rgb24") for f in src.decode(stream)]
    tmp = video.with_name("reencoded.mp4")
    with av.open(str(tmp), "w") as dst:
        out = dst.add_stream(codec, rate=rate)
        out.height, out.width = frames[0].shape[:2]
        out.pix_fmt = "yuv420p"
        for frame in frames:
            dst.mux(out.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        dst.mux(out.encode())
    tmp.replace(video)


def test_a_part_with_another_video_codec_is_refused_before_merging(tiny_dataset, tmp_path):
    from wam4d.collect.job import assemble
    from wam4d.store.video_codecs import check_video_codecs, stream_codec

    parts = tmp_path / "dataset.parts"
    for k in (0, 1):
        shutil.copytree(tiny_dataset.with_name("dataset.parts") / f"slot_{k:06d}", parts / f"slot_{k:06d}")
    roots = [parts / f"slot_{k:06d}" / "dataset" for k in (0, 1)]
    check_video_codecs(roots, "fix")  # as recorded: h264 everywhere
    video = next((roots[1] / "videos").rglob("*.mp4"))
    _reencode(video, "mpeg4")
    assert stream_codec(video) == "mpeg4"
    markers = [json.loads((parts / f"slot_{k:06d}" / "done.json").read_text()) for k in (0, 1)]
    out = tmp_path / "dataset"
    with pytest.raises(Wam4dError) as err:
        assemble(tiny_collect_config(out), parts, out, markers, 0.0)
    msg = str(err.value)
    assert msg.startswith(f"{video}: holds mpeg4 video, but the dataset declares "
                          "observation.images.corner3 as h264")
    assert "delete_episodes" in msg and "slot_NNNNNN" in msg and "wam4d collect --resume" in msg
    assert not out.exists() and not out.with_name("dataset.assembling").exists()
    # AV1 parts that say so pass: the codec is FFmpeg's name ("av1"), not the decoder's
    for root in roots:
        _reencode(next((root / "videos").rglob("*.mp4")), "libsvtav1")
        info = json.loads((root / "meta" / "info.json").read_text())
        info["features"]["observation.images.corner3"]["info"]["video.codec"] = "av1"
        (root / "meta" / "info.json").write_text(json.dumps(info))
    check_video_codecs(roots, "fix")
    info["features"]["observation.images.corner3"]["info"]["video.codec"] = "h264"
    (roots[1] / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(Wam4dError, match=r"slot_000001/dataset/meta/info.json: declares "
                                         r"observation.images.corner3 as 'h264', but .*'av1'"):
        check_video_codecs(roots, "fix")
