"""Perturbations: each changes what it names, grows with its level, survives resets,
is deterministic under its seed and leaves no trace in the next clean episode."""

import numpy as np
import pytest

from wam4d.errors import Wam4dError
from wam4d.eval import PERTURBATIONS
from wam4d.eval.perturb import DIMENSIONS, LEVELS, PerturbedTask, build, pristine
from wam4d.eval.perturb_language import word_distance
from wam4d.registry import UnknownNameError

CAM = "corner3"


@pytest.fixture(scope="module")
def task():
    from wam4d.envs.metaworld import MetaWorldTask

    t = MetaWorldTask("push-v3", image_size=48, cameras=(CAM,))
    yield t
    t.close()


@pytest.fixture(scope="module")
def clean(task):
    env = PerturbedTask(task, [])
    obs = env.reset(7)
    return {"obs": obs.copy(), "image": env.render(CAM), "instruction": env.instruction}


def _field_change(name, task, env, clean):
    """How far the perturbed episode is from the clean one, in what ``name`` says it changes."""
    snap, m = pristine(task), task.model
    cid = m.camera(CAM).id
    if name == "camera":
        return (np.linalg.norm(m.cam_pos[cid] - snap.model["cam_pos"][cid])
                + np.linalg.norm(m.cam_quat[cid] - snap.model["cam_quat"][cid])
                + abs(m.cam_fovy[cid] - snap.model["cam_fovy"][cid]) / 10)
    if name == "robot":
        return np.linalg.norm(task.obs[:3] - clean["obs"][:3])
    if name == "language":
        return word_distance(clean["instruction"], env.instruction)
    if name == "light":
        return (np.abs(m.light_diffuse - snap.model["light_diffuse"]).sum()
                + np.abs(m.light_dir - snap.model["light_dir"]).sum()
                + np.abs(np.asarray(m.vis.headlight.diffuse) - snap.headlight["diffuse"]).sum())
    if name == "background":
        return np.abs(m.tex_data.astype(np.int16) - snap.model["tex_data"]).mean()
    if name == "noise":
        return np.abs(env.render(CAM).astype(np.float64) - clean["image"]).mean()
    if name == "layout":
        box = task.env._random_reset_space
        return float(np.sum(box.high - box.low) - np.sum(snap.reset_high - snap.reset_low))
    raise AssertionError(name)


def test_registry_lists_the_seven_dimensions():
    assert [n for n in PERTURBATIONS.names() if "/" not in n] == sorted(DIMENSIONS)
    assert [n for n in PERTURBATIONS.names() if "/" in n] == sorted(f"libero/{d}" for d in DIMENSIONS)
    with pytest.raises(UnknownNameError, match="available: background, camera"):
        build("fog", 1)
    with pytest.raises(Wam4dError, match="level 6 is not one of 1, 2, 3, 4, 5"):
        build("camera", 6)
    with pytest.raises(Wam4dError, match="listed twice"):
        PerturbedTask(object(), [build("noise", 1), build("noise", 2)])


@pytest.mark.parametrize("name", DIMENSIONS)
def test_perturbation_changes_its_field_and_grows_with_level(name, task, clean):
    seeds = (7, 8, 9) if name == "language" else (7,)
    changes = []
    for level in LEVELS:
        vals = []
        for seed in seeds:
            env = PerturbedTask(task, [build(name, level, seed=3)])
            env.reset(seed)
            if seed == 7:
                vals.append(_field_change(name, task, env, clean))
            else:  # compare with the clean instruction of the same task
                vals.append(word_distance(task.instruction, env.instruction))
        changes.append(float(np.mean(vals)))
    assert changes[0] > 0, f"{name} level 1 changed nothing"
    assert all(b > a for a, b in zip(changes, changes[1:], strict=False)), (name, changes)


@pytest.mark.parametrize("name", DIMENSIONS)
def test_perturbation_survives_resets_and_is_seeded(name, task, clean):
    def episode(seed, pert_seed):
        env = PerturbedTask(task, [build(name, 3, seed=pert_seed)])
        obs = env.reset(seed)
        return obs.copy(), env.render(CAM), env.instruction, env.describe()

    env = PerturbedTask(task, [build(name, 3, seed=1)])
    env.reset(11)
    env.step(np.zeros(4))
    obs2 = env.reset(12)  # the second reset of the same wrapper re-applies the perturbation
    again = (obs2.copy(), env.render(CAM), env.instruction, env.describe())
    fresh = episode(12, 1)
    assert np.array_equal(again[0], fresh[0]) and np.array_equal(again[1], fresh[1])
    assert again[2] == fresh[2] and again[3] == fresh[3]
    other = episode(12, 2)  # another perturbation seed draws another change
    assert not (np.array_equal(other[1], fresh[1]) and other[2] == fresh[2]
                and np.array_equal(other[0], fresh[0])), name
    # a clean episode afterwards is exactly the clean episode: nothing leaks
    back = PerturbedTask(task, [])
    obs = back.reset(7)
    assert np.array_equal(obs, clean["obs"]) and np.array_equal(back.render(CAM), clean["image"])
    assert back.instruction == clean["instruction"]


def test_visual_perturbations_change_the_rendered_image(task, clean):
    for name in ("camera", "light", "background", "noise"):
        env = PerturbedTask(task, [build(name, 2)])
        env.reset(7)
        assert np.abs(env.render(CAM).astype(int) - clean["image"]).mean() > 1.0, name


def test_layout_leaves_the_training_box(task):
    env = PerturbedTask(task, [build("layout", 5)])
    outside = []
    for seed in range(8):
        env.reset(seed)
        outside.append(env.describe()[0]["outside_training_box"])
    assert any(outside)
    snap = pristine(task)
    vec = np.asarray(task.env._last_rand_vec)
    assert vec[2] >= snap.reset_low[2] - 1e-9  # objects never start below the table


def test_sensor_noise_of_a_frame_depends_on_its_step_not_on_earlier_renders(task):
    """A video renders every step, a rollout only at decisions: the frames they share are equal."""
    env = PerturbedTask(task, [build("noise", 2)])
    frames = {}
    for every_step in (True, False):
        env.reset(7)
        for _ in range(3):
            if every_step:
                env.render(CAM)
            env.step(np.zeros(4))
        frames[every_step] = env.render(CAM)
    assert np.array_equal(frames[True], frames[False])
    env.step(np.zeros(4))
    assert not np.array_equal(env.render(CAM), frames[True])  # the next step draws new noise
