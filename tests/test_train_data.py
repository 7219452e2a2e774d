"""Training windows, sampler, statistics, preprocessing; a dataset in another layout."""

import json
import shutil

import numpy as np
import pytest
import torch
from fixtures_train import tiny_train_config

from wam4d.errors import Wam4dError
from wam4d.models import inputs as I
from wam4d.store.episodes import inspect_dataset
from wam4d.train import data as D

# ----------------------------------------------------------------- windows


def test_window_starts_stay_in_episode_and_in_one_clip():
    spec = D.WindowSpec(future_frames=2, frame_stride=2, action_chunk=4)  # frames t, t+2, t+4
    assert spec.offsets.tolist() == [0, 2, 4] and spec.span == 4
    assert D.window_starts(10, spec).tolist() == [0, 1, 2, 3, 4, 5]  # t + 4 <= 9
    ids = np.arange(10)
    clips = np.array([0] * 6 + [1] * 4)  # clip 0: frames 0..5, clip 1: 6..9
    assert D.window_starts(10, spec, ids, clips).tolist() == [0, 1]
    # a cache holding every 2nd frame only: windows must start on cached frames
    even = np.arange(0, 10, 2)
    assert D.window_starts(10, spec, even, np.zeros(5, int)).tolist() == [0, 2, 4]
    chunky = D.WindowSpec(future_frames=1, frame_stride=2, action_chunk=6)  # chunk outlasts frames
    assert chunky.span == 5 and D.window_starts(7, chunky).tolist() == [0, 1]


def test_sampler_is_seeded_resumable_and_splits_ranks():
    full = D.WindowSampler(10, 3, seed=4)
    it = iter(full)
    first = [next(it) for _ in range(7)]  # 3 batches per epoch: crosses two epoch boundaries
    assert len(full) == 3 and all(len(b) == 3 for b in first)
    assert len({i for b in first[:3] for i in b}) == 9  # no repeats inside an epoch
    assert first[:3] != first[3:6]  # each epoch has its own order
    resumed = iter(D.WindowSampler(10, 3, seed=4, start=4))
    assert [next(resumed) for _ in range(3)] == first[4:7]
    r0 = next(iter(D.WindowSampler(10, 2, seed=4, rank=0, world=2)))
    r1 = next(iter(D.WindowSampler(10, 2, seed=4, rank=1, world=2)))
    assert not set(r0) & set(r1)
    with pytest.raises(Wam4dError, match="cannot fill one batch"):
        D.WindowSampler(3, 4, seed=0)


def test_stats_and_normalisation_roundtrip():
    arrays = D.EpisodeArrays({}, {0: np.array([[0.0, 1.0], [2.0, 1.0]], np.float32)},
                             {0: np.array([[1.0], [3.0]], np.float32)}, {0: "x"})
    st = I.Stats.compute(arrays, [0])
    assert st.state_mean.tolist() == [1.0, 1.0]
    assert st.state_std.tolist() == pytest.approx([1.0, 0.01])  # constant dim: floor
    assert st.norm_action(np.array([3.0], np.float32)).tolist() == [1.0]
    back = I.Stats.from_dict(st.to_dict())
    assert back.denorm_action(back.norm_action(np.array([2.5], np.float32))).tolist() == [2.5]


def test_minmax_action_norm_maps_the_training_range_onto_unit_interval():
    actions = np.array([[-0.5, 1.0], [1.0, 1.0], [0.7, 1.0], [0.9, 1.0]], np.float32)
    arrays = D.EpisodeArrays({}, {0: np.zeros((4, 1), np.float32)}, {0: actions}, {0: "x"})
    st = I.Stats.compute(arrays, [0], action_norm="minmax")
    normed = st.norm_action(actions)
    assert normed[:, 0].min() == pytest.approx(-1.0) and normed[:, 0].max() == pytest.approx(1.0)
    assert st.action_std[1] == pytest.approx(0.01)  # a constant dimension keeps the floor
    meanstd = I.Stats.compute(arrays, [0])
    assert not np.allclose(meanstd.norm_action(actions)[:, 0], normed[:, 0])
    with pytest.raises(ValueError, match="action_norm"):
        I.Stats.compute(arrays, [0], action_norm="range")


def test_model_size_keeps_aspect_and_preprocess_matches_loader(tiny_dataset):
    assert I.model_hw((128, 128), 64, 8) == (64, 64)
    assert I.model_hw((480, 640), 48, 8) == (48, 64)
    info = inspect_dataset(tiny_dataset, "corner3", "observation.state", "action")
    assert info.camera == "observation.images.corner3" and info.frame_hw == (128, 128)
    assert info.tasks == ["reach-v3", "button-press-v3"] and info.fps == 80
    arrays = D.load_episodes(info, [1], (32, 32))
    from wam4d.store.episodes import DatasetSource

    raw = DatasetSource(tiny_dataset).frames(1, info.camera, np.array([5]))[0]
    assert raw.shape == (128, 128, 3)
    via_policy = I.preprocess(raw, (32, 32))
    via_loader = I.normalise_frames(torch.from_numpy(arrays.frames[1][5]))
    assert torch.equal(via_policy, via_loader) and via_policy.shape == (3, 32, 32)
    assert arrays.instruction[1] == "reach the goal position"
    assert arrays.state[1].shape == (info.episode_lengths[1], 8)
    assert np.array_equal(I.to_uint8(via_loader), arrays.frames[1][5])


def test_the_reader_gives_the_state_action_and_task_lerobot_gives(tiny_dataset):
    """The store's reader reads the frame files itself (no private lerobot API); lerobot's own
    dataset item is the reference."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from wam4d.store.episodes import DatasetSource

    source = DatasetSource(tiny_dataset)
    steps = source.steps([1, 0], ("observation.state", "action"))
    assert sorted(steps) == [0, 1] and [len(steps[e]) for e in (0, 1)] == source.episode_lengths[:2]
    assert steps[1].values["action"].dtype == np.float32
    ds = LeRobotDataset("wam4d/metaworld", root=tiny_dataset, video_backend="pyav")
    for i in (0, 7):
        item = ds[source.episode_lengths[0] + i]
        assert (int(item["episode_index"]), int(item["frame_index"])) == (1, i)
        assert np.array_equal(steps[1].values["observation.state"][i], item["observation.state"].numpy())
        assert np.array_equal(steps[1].values["action"][i], item["action"].numpy())
        assert steps[1].task == item["task"]


def test_missing_camera_and_feature_fail_naming_what_exists(tiny_dataset):
    with pytest.raises(Wam4dError, match="no camera 'wrist'.*observation.images.corner3"):
        inspect_dataset(tiny_dataset, "wrist", "observation.state", "action")
    with pytest.raises(Wam4dError, match="train.state_key.*observation.joints"):
        inspect_dataset(tiny_dataset, "", "observation.joints", "action")


def test_dataset_without_frames_fails_before_lerobot_looks_for_them(tiny_dataset, tmp_path):
    data = tmp_path / "dataset"
    shutil.copytree(tiny_dataset, data, ignore=shutil.ignore_patterns("geometry.zarr", "data"))
    with pytest.raises(Wam4dError, match=r"train.dataset: .*dataset: not a complete LeRobot v3 dataset, "
                                         r"missing: data/ .*never downloads"):
        inspect_dataset(data, "", "observation.state", "action")
    with pytest.raises(Wam4dError, match=r"train.dataset: .*nope: no such dataset directory"):
        inspect_dataset(tmp_path / "nope", "", "observation.state", "action")


def test_privileged_state_is_outside_lerobots_inputs_and_an_old_dataset_reads_with_a_note(
        tiny_dataset, tmp_path, caplog):
    """A stock LeRobot policy takes every observation.* feature as an input: the privileged
    state is kept out of that namespace; a dataset that still has it there reads as before."""
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.utils import dataset_to_policy_features

    info = json.loads((tiny_dataset / "meta" / "info.json").read_text())
    inputs = dataset_to_policy_features(info["features"])
    assert "privileged.environment_state" in info["features"]
    assert "privileged.environment_state" not in inputs
    assert not [k for k, f in inputs.items() if f.type is FeatureType.ENV]
    with caplog.at_level("WARNING", logger="wam4d.store"):
        inspect_dataset(tiny_dataset, "", "observation.state", "action")
    assert "privileged state" not in caplog.text

    old = tmp_path / "old"
    shutil.copytree(tiny_dataset, old, ignore=shutil.ignore_patterns("geometry.zarr"))
    feats = info["features"]
    info["features"] = {("observation.environment_state" if k == "privileged.environment_state"
                         else k): v for k, v in feats.items()}
    (old / "meta" / "info.json").write_text(json.dumps(info))
    assert dataset_to_policy_features(info["features"])["observation.environment_state"].type \
        is FeatureType.ENV
    with caplog.at_level("WARNING", logger="wam4d.store"):
        got = inspect_dataset(old, "", "observation.state", "action")
    assert got.state_dim == 8 and got.episode_lengths
    assert caplog.text.count("observation.environment_state") == 1
    assert "wam4d collect --overwrite" in caplog.text
    caplog.clear()  # a dataset wam4d did not collect chose the key itself: nothing to say
    (old / "meta" / "wam4d_collect.json").unlink()
    with caplog.at_level("WARNING", logger="wam4d.store"):
        inspect_dataset(old, "", "observation.state", "action")
    assert "privileged state" not in caplog.text


# --------------------------------------------------- a dataset shaped otherwise


def write_foreign_dataset(root, episodes=3, length=24):
    """Two 48x64 cameras stored as images, 30 fps, 6-d joints, 7-d actions, free-form tasks."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    feats = {"observation.images.front": {"dtype": "image", "shape": (48, 64, 3),
                                          "names": ["height", "width", "channels"]},
             "observation.images.wrist": {"dtype": "image", "shape": (48, 64, 3),
                                          "names": ["height", "width", "channels"]},
             "observation.joints": {"dtype": "float32", "shape": (6,), "names": None},
             "action": {"dtype": "float32", "shape": (7,), "names": None}}
    ds = LeRobotDataset.create("local/foreign", fps=30, features=feats, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for ep in range(episodes):
        task = ["stack the red block on the blue one", "wipe the table"][ep % 2]
        for i in range(length):
            img = np.full((48, 64, 3), 40, np.uint8)
            img[10:20, (2 * i + 5 * ep) % 54:(2 * i + 5 * ep) % 54 + 10] = (200, 50, 50)
            ds.add_frame({"observation.images.front": img, "observation.images.wrist": img[::-1].copy(),
                          "observation.joints": rng.normal(size=6).astype(np.float32),
                          "action": rng.normal(size=7).astype(np.float32), "task": task})
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def foreign_dataset(tmp_path_factory):
    return write_foreign_dataset(tmp_path_factory.mktemp("foreign") / "ds")


def test_other_layout_trains_cached_with_pooling_and_acts(foreign_dataset, tmp_path):
    from wam4d.config import ExtractConfig
    from wam4d.extract.job import extract
    from wam4d.models.policy import load_policy
    from wam4d.train.trainer import train

    info = inspect_dataset(foreign_dataset, "wrist", "observation.joints", "action")
    assert (info.camera, info.frame_hw, info.fps, info.state_dim, info.action_dim) == (
        "observation.images.wrist", (48, 64), 30.0, 6, 7)
    assert info.tasks == [] and len(info.cameras) == 2
    cache = tmp_path / "cache"
    extract(ExtractConfig(dataset=str(foreign_dataset), output=str(cache), teacher="random",
                          teacher_args={"patch": 8, "dim": 8}, clip_frames=12,
                          cameras=("observation.images.wrist",)))
    # teacher grid 6x8 on 48x64 frames; WAM 24x32 px with 8 px patches = 3x4 -> pooled 2x2
    cfg = tiny_train_config(tmp_path / "run", foreign_dataset, cache, camera="wrist",
                            state_key="observation.joints", image_size=24, steps=2, val_fraction=0.34)
    last = train(cfg)
    assert np.isfinite(last["loss/motion"]) and np.isfinite(last["loss/dest"])
    policy = load_policy(tmp_path / "run")
    assert policy.model_hw == (24, 32) and policy.image_size == (48, 64)
    assert policy.tasks == ["stack the red block on the blue one", "wipe the table"]
    act = policy.act(np.zeros((48, 64, 3), np.uint8), np.zeros(6), "wipe the table", flow_steps=2)
    assert act.shape == (4, 7) and np.isfinite(act).all()
    bad = tiny_train_config(tmp_path / "run2", foreign_dataset, cache, camera="wrist",
                            state_key="observation.joints", image_size=32, steps=1)
    with pytest.raises(Wam4dError, match="grid 6x8 cannot be pooled onto the WAM grid 4x5"):
        train(bad)


def test_the_model_sees_only_the_state_values_asked_for(tmp_path, tiny_dataset):
    from wam4d.models.policy import load_policy
    from wam4d.train.trainer import train

    with pytest.raises(Wam4dError, match=r"train.state_dims: \[0, 8\].*0: hand_x"):
        train(tiny_train_config(tmp_path / "bad", tiny_dataset, state_dims=(0, 8)))
    train(tiny_train_config(tmp_path / "run", tiny_dataset, steps=2, state_dims=(0, 1, 2, 3)))
    policy = load_policy(tmp_path / "run")
    assert policy.model.cfg.state_dim == 4 and policy.state_dim == 8 and policy.state_index == [0, 1, 2, 3]
    assert len(policy.stats.state_mean) == 4
    image = np.zeros((*policy.dataset_hw, 3), dtype=np.uint8)
    state = np.arange(8, dtype=np.float32)
    other = state.copy()
    other[4:] = -5.0  # the previous step's copy: not seen
    act = [policy.act(image, s, policy.instructions[0], flow_steps=2, seed=1) for s in (state, other)]
    assert np.array_equal(act[0], act[1])
    with pytest.raises(ValueError, match="8-d state"):
        policy.act(image, state[:4], policy.instructions[0], flow_steps=2)
