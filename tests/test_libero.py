"""LIBERO environments on the real packages (collected only with the `libero` extra)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from wam4d.envs import libero as lib
from wam4d.errors import Wam4dError

SIZE = 64


@pytest.fixture(scope="module")
def task():
    t = lib.LiberoTask("libero_spatial", 0, image_size=SIZE)
    yield t
    t.close()


def test_libero_reset_step_render_is_seeded(task):
    p0 = task.reset(0)
    q0 = task.data.qpos.copy()
    assert p0.shape == (len(lib.PROPRIO_NAMES),) and np.isfinite(p0).all()
    agent, wrist = task.render("agentview"), task.render("robot0_eye_in_hand")
    assert agent.shape == wrist.shape == (SIZE, SIZE, 3) and agent.dtype == np.uint8
    assert agent.std() > 5 and np.abs(agent.astype(int) - wrist).mean() > 5
    up = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0])
    for _ in range(5):
        p, reward, info = task.step(up)
    assert p[2] > p0[2] + 1e-3  # the end effector rose
    assert info["success"] is False and info["truncated"] is False and reward == 0.0
    assert task.instruction == lib.suite_tasks("libero_spatial")[0][1]

    assert np.array_equal(task.reset(0), p0)  # same seed, same episode
    assert np.array_equal(task.render("agentview"), agent)
    task.set_shadows(True)
    shadowed = task.render("agentview")
    assert (task.model.light_castshadow == 1).all()
    assert np.abs(shadowed.astype(int) - agent).mean() > 0.5
    task.set_shadows(False)
    task.reset(1)
    q1 = task.data.qpos.copy()
    assert not np.allclose(q1, q0)  # another initial scene
    task.reset(1, scene="sampled")  # a placement drawn from the seed: the demonstrations' scenes
    sampled = task.data.qpos.copy()
    assert not np.allclose(sampled, q1)  # not the fixed evaluation scene of that seed
    task.reset(1, scene="sampled")
    assert np.array_equal(task.data.qpos, sampled)  # seeded
    task.reset(2, scene="sampled")
    assert not np.allclose(task.data.qpos, sampled)
    with pytest.raises(Wam4dError, match="unknown LIBERO scene source 'random'"):
        task.reset(0, scene="random")
    with pytest.raises(Wam4dError, match=r"shape \(7,\)"):
        task.step(np.zeros(4))
    with pytest.raises(Wam4dError, match="not rendered"):
        task.render("frontview")


def test_libero_suites_and_tasks():
    assert {"libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90"} <= set(
        lib.suite_names())
    tasks = lib.suite_tasks("libero_object")
    assert len(tasks) == 10 and all(name and text for name, text in tasks)
    assert lib.max_steps("libero_10") > lib.max_steps("libero_spatial")


def test_libero_unknown_suite_task_camera():
    with pytest.raises(Wam4dError, match="unknown LIBERO suite 'libero_nope'.*libero_spatial"):
        lib.LiberoTask("libero_nope", 0)
    with pytest.raises(Wam4dError, match=r"task id 10 .*0\.\.9"):
        lib.LiberoTask("libero_spatial", 10)
    with pytest.raises(Wam4dError, match="task id -1"):
        lib.check_task("libero_goal", -1)
    with pytest.raises(Wam4dError, match="unknown LIBERO camera.*agentview"):
        lib.LiberoTask("libero_spatial", 0, cameras=("top",))


def test_libero_assets_missing_or_incomplete(tmp_path):
    with pytest.raises(Wam4dError, match="assets missing.*make libero"):
        lib.check_assets(tmp_path)
    (tmp_path / "assets" / "textures").mkdir(parents=True)
    with pytest.raises(Wam4dError, match="incomplete.*no articulated_objects, scenes"):
        lib.check_assets(tmp_path)
    import libero.libero

    real = lib.check_assets(Path(libero.libero.__file__).parent)
    assert (real / "scenes").is_dir()


def test_libero_not_installed_names_the_fix(monkeypatch):
    lib._libero.cache_clear()
    monkeypatch.setitem(sys.modules, "libero.libero", None)  # what a missing package gives
    try:
        with pytest.raises(Wam4dError, match="LIBERO is not installed.*make libero"):
            lib.LiberoTask("libero_spatial", 0)
    finally:
        lib._libero.cache_clear()


# Quaternions (x, y, z, w) where the old w >= 0 flip changed the state: near w = 0 (a gripper
# pointing down, where pick-and-place spends its time), w < 0, and ordinary ones.
QUATS = [(0.999, 0.0, 0.04, -0.02), (0.999, 0.0, 0.04, 0.02), (0.7071, 0.7071, 0.0, 0.0),
         (0.0, 0.0, 0.0, 1.0), (0.1, -0.2, 0.3, -0.9), (0.5, 0.5, -0.5, 0.5), (0.6, 0.0, 0.0, -0.8)]


@pytest.mark.parametrize("quat", QUATS)
def test_axis_angle_is_robosuites_and_lerobots(quat):
    """The state's orientation equals robosuite's quat2axisangle and LeRobot's LIBERO processor
    on the same quaternion, including near w = 0 and for w < 0, where the two signs of one
    rotation give vectors 2 pi apart in angle."""
    import torch
    from lerobot.processor.env_processor import LiberoProcessorStep
    from robosuite.utils.transform_utils import quat2axisangle

    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q)
    ours = lib.axis_angle(q)
    np.testing.assert_allclose(ours, quat2axisangle(q.copy()), atol=1e-6)
    theirs = LiberoProcessorStep()._quat2axisangle(torch.tensor(q[None], dtype=torch.float32))[0]
    np.testing.assert_allclose(ours, theirs.numpy(), atol=1e-4)


def test_axis_angle_is_continuous_where_w_changes_sign():
    """Crossing w = 0 along one rotation moves the state a little, not by 2 pi."""
    a = lib.axis_angle(np.array([0.9998, 0.0, 0.0, 0.02]))
    b = lib.axis_angle(np.array([0.9998, 0.0, 0.0, -0.02]))
    assert np.linalg.norm(a - b) < 0.1
    assert np.linalg.norm(a) == pytest.approx(np.pi - 0.04, abs=1e-3)


def test_episode_budgets_of_lerobot_and_the_openvla_scripts():
    assert lib.max_steps("libero_spatial") == 280 == lib.max_steps("libero_spatial", "lerobot")
    assert lib.max_steps("libero_spatial", "openvla") == 220
    assert [lib.max_steps(s, "openvla") for s in ("libero_object", "libero_goal", "libero_10")] == [280, 300, 520]
    with pytest.raises(Wam4dError, match="unknown LIBERO episode budget 'oft'.*lerobot, openvla"):
        lib.max_steps("libero_spatial", "oft")
