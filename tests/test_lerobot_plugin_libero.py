"""The LIBERO conventions ``wam4d export`` records, checked against LeRobot's own LIBERO
environment: its frame after ``LiberoProcessorStep``, turned as recorded, is wam4d's render of
the same scene, and its state is wam4d's state (collected only with the `libero` extra)."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_policy_wam4d.configuration_wam4d import IMAGE_TRANSFORMS
from lerobot_policy_wam4d.export import conventions
from lerobot_policy_wam4d.modeling_wam4d import wam4d_images
from wam4d.envs import libero as lib

SIZE = 128


@pytest.fixture(scope="module")
def scenes():
    """Scene 0 of libero_spatial task 0 in LeRobot's environment, as lerobot-eval's rollout
    hands it to the policy (preprocess_observation, then the environment's own preprocessor),
    and in wam4d's."""
    from lerobot.envs.configs import LiberoEnv
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.envs.utils import preprocess_observation
    from lerobot.policies.factory import make_policy_config

    cfg = LiberoEnv(task="libero_spatial", task_ids=[0], observation_height=SIZE, observation_width=SIZE)
    env = make_env(cfg, n_envs=1)["libero_spatial"][0]
    try:
        obs, _ = env.reset(seed=[0])
    finally:
        env.close()
    env_pre, _ = make_env_pre_post_processors(env_cfg=cfg, policy_cfg=make_policy_config("act"))
    batch = env_pre(preprocess_observation(obs))
    task = lib.LiberoTask("libero_spatial", 0, image_size=SIZE)
    try:
        state = task.reset(0)
        image = task.render("agentview")
    finally:
        task.close()
    return batch, image, state


def test_lerobots_libero_batch_becomes_wam4ds_observation(scenes):
    batch, image, state = scenes
    conv = conventions({"dataset": {"camera": "observation.images.agentview"}}, "libero")
    pixels = batch[conv["image_key"]]  # LeRobot renders 256 px whatever it is asked: resized
    errors = {name: np.abs(wam4d_images(pixels, name, (SIZE, SIZE))[0].astype(int) - image).mean()
              for name in IMAGE_TRANSFORMS}
    assert min(errors, key=errors.get) == conv["image_transform"] == "hflip", errors
    assert errors["hflip"] < 0.5 * min(v for k, v in errors.items() if k != "hflip"), errors
    lerobot_state = batch["observation.state"][0].numpy()
    assert lerobot_state.shape == (conv["state_size"],) and not conv["state_index"]
    np.testing.assert_allclose(lerobot_state, state, atol=2e-3)
