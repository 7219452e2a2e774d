"""Stage 0 on LIBERO: scripted pick-and-place demos as a LeRobotDataset plus sidecar.

Collected only with the optional `libero` extra (see conftest.py). Building a
LIBERO scene takes ~20 s here, so the module collects one tiny dataset (two
demos of libero_spatial/0 at 64 px, one worker) and builds one scene of its own.
"""

import numpy as np
import pytest

from wam4d.cli.commands import main
from wam4d.config import CollectConfig
from wam4d.errors import Wam4dError
from wam4d.store.dataset_meta import read_collect_provenance
from wam4d.store.sidecar import Sidecar

TASK = "libero_spatial/0"
CAMERAS = ("agentview", "robot0_eye_in_hand")
SIZE = 64
AGENT = "observation.images.agentview"
BOWL = "akita_black_bowl_1_main"


def libero_config(output, **overrides) -> CollectConfig:
    base = dict(benchmark="libero", output=str(output), repo_id="wam4d/libero", tasks=(TASK,),
                episodes_per_task=2, max_attempts_per_episode=1, horizon=200, image_size=SIZE,
                cameras=CAMERAS, workers=1, seed=0)
    base.update(overrides)
    return CollectConfig(**base)


def episode_rows(root, episode: int) -> dict[str, list]:
    """State and action rows of one episode, read from the dataset's parquet files."""
    import pandas as pd

    table = pd.concat(pd.read_parquet(p) for p in sorted((root / "data").rglob("*.parquet")))
    table = table[table["episode_index"] == episode].sort_values("frame_index")
    return {k: list(table[k]) for k in ("observation.state", "action")}


@pytest.fixture(scope="module")
def libero_dataset(tmp_path_factory):
    from wam4d.collect.job import collect

    out = tmp_path_factory.mktemp("collect_libero") / "dataset"
    collect(libero_config(out))
    return out


@pytest.fixture(scope="module")
def scene():
    from wam4d.envs.libero import LiberoTask

    task = LiberoTask("libero_spatial", 0, image_size=SIZE)
    yield task
    task.close()


def test_libero_demos_reopen_with_lerobot(libero_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from wam4d.envs.libero import suite_tasks

    ds = LeRobotDataset("wam4d/libero", root=libero_dataset, video_backend="pyav")
    assert ds.meta.total_episodes == 2 and ds.fps == 20
    assert ds.meta.robot_type == "panda"
    assert "observation.environment_state" not in ds.meta.features
    item = ds[0]
    for cam in CAMERAS:
        assert tuple(item[f"observation.images.{cam}"].shape) == (3, SIZE, SIZE)
        assert float(item[f"observation.images.{cam}"].std()) > 0.05  # a real image
    assert tuple(item["observation.state"].shape) == (8,) and tuple(item["action"].shape) == (7,)
    assert item["task"] == suite_tasks("libero_spatial")[0][1]
    rows = episode_rows(libero_dataset, 0)
    state, action = np.stack(rows["observation.state"]), np.stack(rows["action"])
    assert len(state) == ds.meta.episodes[0]["length"]
    assert state[:, 2].min() < state[0, 2] - 0.15  # the hand went down to the bowl
    assert action[0, 6] == -1.0 and (action[:, 6] == 1.0).any()  # open at first, then grasped
    prov = read_collect_provenance(libero_dataset)
    assert prov["source"] == "libero" and prov["fps"] == 20
    assert prov["state_convention"] == "robosuite-axis-angle"  # robosuite's and LeRobot's orientation
    assert prov["expert_success"][TASK] == {"successes": 2, "attempts": 2, "rate": 1.0}
    assert prov["unsolved_tasks"] == [] and prov["demo_seeds"][TASK] == [0, 1]
    assert prov["demo_scenes"] == "sampled"  # never one of the fixed evaluation scenes
    assert set(prov["cameras"]) == set(CAMERAS)
    assert prov["environment"]["packages"]["mujoco"]


def test_libero_frames_are_the_recorded_states(libero_dataset, scene):
    """Frame 0 of episode 0 is the sampled scene of seed 0 after reset; the sidecar matches the dataset."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("wam4d/libero", root=libero_dataset, video_backend="pyav")
    proprio = scene.reset(0, scene="sampled")
    frame = (ds[0][AGENT].numpy().transpose(1, 2, 0) * 255).astype(int)
    other = (ds[int(ds.meta.episodes[0]["length"]) - 1][AGENT].numpy().transpose(1, 2, 0) * 255).astype(int)
    live = scene.render("agentview").astype(int)
    assert np.abs(frame - live).mean() < 0.5 * np.abs(other - live).mean()  # h264: close, not exact
    np.testing.assert_allclose(ds[0]["observation.state"].numpy(), proprio, atol=1e-6)
    side = Sidecar.open(libero_dataset / "geometry.zarr")
    assert side.episode_indices() == [0, 1]
    for ep in range(2):
        geo = side.episode(ep)
        n = int(ds.meta.episodes[ep]["length"])
        assert geo.length == n and geo.cameras["agentview"].depth.shape == (n, SIZE, SIZE)
        assert geo.cameras["robot0_eye_in_hand"].T_world_cam.shape == (n, 4, 4)
    assert side.episode_body_names(0) == scene.body_names()


def test_replayed_state_renders_what_the_step_showed(scene):
    """Rendering from a stored simulator state gives the frame of that step (to a physics substep)."""
    scene.reset(1)
    for _ in range(4):
        scene.step(np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]))
    state, live = scene.get_state(), scene.render("robot0_eye_in_hand").astype(int)
    for _ in range(4):
        scene.step(np.array([0.0, 0.5, -0.5, 0.0, 0.0, 0.0, 1.0]))
    moved = scene.render("robot0_eye_in_hand").astype(int)
    scene.set_state(state)
    again = scene.render("robot0_eye_in_hand").astype(int)
    assert np.abs(again - live).mean() < 1.0 < np.abs(moved - live).mean()


def test_libero_sidecar_feeds_the_oracle(libero_dataset):
    """The oracle's field of a clip: bowl points move with the bowl, the table's stay put."""
    from wam4d.extract.clips import read_clip
    from wam4d.extract.oracle import OracleTeacher
    from wam4d.store.episodes import DatasetSource

    source = DatasetSource(libero_dataset)
    n = source.episode_lengths[0]
    ids = np.linspace(0, n - 1, 16).round().astype(int)
    clip = read_clip(source, 0, AGENT, ids, geometry=True)
    fld = OracleTeacher.from_args({"query_stride": 2}).field(clip)
    names = source.sidecar.episode_body_names(0)
    seg0 = clip.geometry.segmentation[0][fld.query_uv[:, 1], fld.query_uv[:, 0]]
    pos = fld.positions()[0]  # [Q, T, 3] from frame 0, scene units
    rise = pos - pos[:, :1]
    bowl = seg0 == names.index(BOWL)
    fixed = np.isin(seg0, [i for i, b in enumerate(names)
                           if b in ("world", "table") or b.startswith(("wooden_cabinet", "flat_stove"))])
    assert bowl.sum() >= 3 and fixed.sum() >= 30
    assert np.linalg.norm(rise[bowl], axis=-1).max(1).min() > 0.05
    assert np.linalg.norm(rise[fixed], axis=-1).max() < 1e-3
    assert fld.metric and np.isfinite(fld.control).all()


def test_libero_collect_refuses_bad_tasks_and_cameras(tmp_path):
    from wam4d.collect.job import collect

    cases = [((TASK,), ("corner3",), r"corner3 is not a LIBERO camera.*agentview"),
             (("libero_spatial/10",), CAMERAS, r"task id 10 .*0\.\.9"),
             (("libero_nope/0",), CAMERAS, r"unknown LIBERO suite 'libero_nope'.*libero_spatial"),
             (("reach-v3",), CAMERAS, r"not SUITE/ID.*--list-tasks"),
             (("libero_goal/0",), CAMERAS, r"expert cannot solve goal")]
    for tasks, cameras, match in cases:
        with pytest.raises(Wam4dError, match=match):
            collect(libero_config(tmp_path / "ds", tasks=tasks, cameras=cameras))
    assert not (tmp_path / "ds.parts").exists()  # refused before anything was written


def test_libero_not_installed_names_the_fix(tmp_path, monkeypatch):
    import sys

    from wam4d.collect.job import collect
    from wam4d.envs import libero as lib

    for cached in (lib._libero, lib._benchmarks, lib._suite):
        cached.cache_clear()
    monkeypatch.setitem(sys.modules, "libero.libero", None)
    try:
        with pytest.raises(Wam4dError, match="LIBERO is not installed.*make libero"):
            collect(libero_config(tmp_path / "ds"))
    finally:
        for cached in (lib._libero, lib._benchmarks, lib._suite):
            cached.cache_clear()


def test_list_tasks_names_libero_tasks(capsys):
    assert main(["collect", "--collect.benchmark=libero", "--list-tasks"]) == 0
    out = capsys.readouterr().out
    assert "libero_spatial/0 " in out and "libero_object/9 " in out
    assert "pick up the black bowl between the plate and the ramekin" in out
    assert "libero_10/0 " in out and "(no scripted expert for this goal)" in out
    line = next(ln for ln in out.splitlines() if ln.lstrip().startswith("libero_spatial/4 "))
    assert "the scripted expert fails here: the bowl in the drawer is beyond the arm's reach" in line


def test_run_report_names_the_benchmark(libero_dataset):
    from wam4d.cli.report import dataset_section

    section = dataset_section(libero_dataset.parent)
    assert section.paragraphs[0].startswith("LIBERO scripted experts; cameras agentview, robot0_eye_in_hand")
