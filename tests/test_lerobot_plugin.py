"""A tiny checkpoint exported with ``wam4d export`` and loaded by LeRobot's own code, as
``lerobot-eval`` loads a policy: the plugin found by ``load_plugin`` (what
``--policy.discover_packages_path`` runs), the config read from the folder, ``make_policy`` with
the environment's features and ``make_pre_post_processors`` with lerobot-eval's overrides. Its
actions are wam4d's own policy's for the same observation and seed."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from fixtures_train import tiny_train_config

from wam4d.errors import Wam4dError
from wam4d.models.inputs import resize_frames
from wam4d.models.policy import load_policy


@pytest.fixture(scope="module")
def run(tmp_path_factory, tiny_dataset) -> Path:
    """A baseline run of 4 steps on ``tiny_dataset`` (Meta-World, camera corner3, 8-d state)."""
    from wam4d.train.trainer import train

    out = tmp_path_factory.mktemp("plugin") / "run"
    train(tiny_train_config(out, tiny_dataset))
    return out


@pytest.fixture(scope="module")
def exported(run, tmp_path_factory) -> Path:
    from wam4d.cli.commands import main

    to = tmp_path_factory.mktemp("plugin_export") / "policy"
    assert main(["export", str(run), "--to", str(to)]) == 0
    return to


def lerobot_policy(folder: Path):
    """Policy and processors exactly as lerobot_eval.eval_main builds them."""
    from lerobot.configs.parser import load_plugin
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.configs import MetaworldEnv
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    load_plugin("lerobot_policy_wam4d")
    cfg = PreTrainedConfig.from_pretrained(str(folder))
    cfg.pretrained_path = folder
    policy = make_policy(cfg=cfg, env_cfg=MetaworldEnv(task="reach-v3"), rename_map={})
    policy.eval()
    pre, post = make_pre_post_processors(
        policy_cfg=cfg, pretrained_path=str(folder),
        preprocessor_overrides={"device_processor": {"device": str(policy.config.device)},
                                "rename_observations_processor": {"rename_map": {}}})
    return policy, pre, post


def lerobot_batch(image: np.ndarray, agent_pos: np.ndarray, task: str) -> dict:
    """A Meta-World observation as lerobot-eval's rollout hands it to the preprocessor."""
    from lerobot.envs.utils import preprocess_observation

    obs = preprocess_observation({"pixels": image[None], "agent_pos": agent_pos[None]})
    return {**obs, "task": [task]}


def test_export_writes_a_lerobot_policy_folder(exported, run):
    names = {p.name for p in exported.iterdir()}
    assert {"config.json", "model.safetensors", "policy_preprocessor.json",
            "policy_postprocessor.json"} <= names
    doc = json.loads((exported / "config.json").read_text())
    assert doc["type"] == "wam4d" and doc["benchmark"] == "metaworld"
    assert doc["image_key"] == "observation.image" and doc["image_transform"] == "rot180"  # corner3
    assert doc["state_previous"] is True and doc["input_features"]["observation.state"]["shape"] == [4]
    record = doc["checkpoint"]
    assert record["frame_stride"] == 2 and record["meta"]["dataset"]["frame_hw"] == [128, 128]
    assert record["meta"]["stats"]["action_std"] and record["meta"]["text"]["dim"] > 0
    steps = json.loads((exported / "policy_preprocessor.json").read_text())["steps"]
    assert [s["registry_name"] for s in steps] == ["rename_observations_processor",
                                                   "to_batch_processor", "device_processor"]
    # wam4d's own loader reads the folder: the same EMA weights, the same actions
    mine, theirs = load_policy(exported), load_policy(run)
    assert mine.step == theirs.step and mine.frame_stride == theirs.frame_stride
    assert np.array_equal(mine.mean_frame, theirs.mean_frame)
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (128, 128, 3), dtype=np.uint8)
    state = rng.normal(size=8).astype(np.float32)
    assert np.array_equal(mine.act(image, state, "reach", seed=3), theirs.act(image, state, "reach", seed=3))


def test_select_action_is_wam4ds_act(exported, run):
    policy, pre, post = lerobot_policy(exported)
    assert type(policy).__name__ == "Wam4dPolicy" and type(policy).__module__ == "lerobot_policy_wam4d.modeling_wam4d"
    wam = load_policy(run)
    rng = np.random.default_rng(1)
    upright = rng.integers(0, 255, (128, 128, 3), dtype=np.uint8)  # what wam4d renders
    agent_pos = rng.normal(size=4).astype(np.float32)
    task = wam.instructions[0]
    batch = lerobot_batch(np.ascontiguousarray(upright[::-1, ::-1]), agent_pos, task)  # LeRobot's corner3

    def step(obs: dict) -> np.ndarray:
        with torch.inference_mode():
            return post(policy.select_action(pre(obs))).numpy()

    policy.reset()
    torch.manual_seed(7)
    seed = int(torch.randint(0, 2**31 - 1, (1,)))
    torch.manual_seed(7)
    got = np.concatenate([step(batch) for _ in range(wam.action_chunk)])
    want = wam.act(upright, np.concatenate([agent_pos, agent_pos]), task, seed=seed)
    assert got.shape == (wam.action_chunk, 4)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    # the queue is spent: the next step predicts again, from the state one step earlier
    moved = lerobot_batch(np.ascontiguousarray(upright[::-1, ::-1]), agent_pos + 1, task)
    torch.manual_seed(8)
    seed = int(torch.randint(0, 2**31 - 1, (1,)))
    torch.manual_seed(8)
    np.testing.assert_allclose(step(moved)[0], wam.act(
        upright, np.concatenate([agent_pos + 1, agent_pos]), task, seed=seed)[0], rtol=0, atol=1e-6)
    # reset empties the queue and the remembered state: the first step again
    policy.reset()
    torch.manual_seed(7)
    np.testing.assert_allclose(step(batch)[0], got[0], rtol=0, atol=1e-6)
    chunk = policy.predict_action_chunk(pre(batch))
    assert tuple(chunk.shape) == (1, wam.action_chunk, 4)


def test_conventions_come_from_the_config(exported):
    policy, pre, _ = lerobot_policy(exported)
    rng = np.random.default_rng(2)
    image = rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)  # another resolution: resized
    batch = pre(lerobot_batch(image, np.arange(4, dtype=np.float32), "reach"))
    for transform, want in (("rot180", image[::-1, ::-1]), ("hflip", image[:, ::-1]), ("none", image)):
        policy.config.image_transform = transform
        images, states, tasks = policy.observation(batch)
        assert images.shape == (1, 128, 128, 3) and tasks == ["reach"]
        assert np.array_equal(images[0], resize_frames(np.ascontiguousarray(want), (128, 128)))
    policy.config.state_index, policy.config.state_previous = [3, 2, 1, 0], False
    assert policy.observation(batch)[1].tolist() == [[3, 2, 1, 0]]
    del batch["task"]
    with pytest.raises(ValueError, match="task"):
        policy.observation(batch)


def test_export_replaces_only_its_own_folder(exported, run, tmp_path):
    from lerobot_policy_wam4d.export import export

    with pytest.raises(Wam4dError, match="--overwrite"):
        export(run, exported)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep")
    with pytest.raises(Wam4dError, match="not a folder"):
        export(run, foreign, overwrite=True)
    assert (foreign / "notes.txt").read_text() == "keep"
    assert not (tmp_path / "foreign.partial").exists()  # refused before anything was written
    again = export(run, tmp_path / "again", n_action_steps=2)
    assert json.loads((again / "config.json").read_text())["n_action_steps"] == 2


def test_lerobot_evals_rollout_runs_the_plugin(exported):
    """One short Meta-World episode through lerobot-eval's own rollout loop and environment."""
    from lerobot.envs.configs import MetaworldEnv
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.scripts.lerobot_eval import rollout

    policy, pre, post = lerobot_policy(exported)
    env_cfg = MetaworldEnv(task="reach-v3")
    env = make_env(env_cfg, n_envs=1)["reach-v3"][0]
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    try:
        env.envs[0]._max_episode_steps = 6  # what rollout reads as the episode's length
        runs = []
        for _ in range(2):
            torch.manual_seed(0)
            runs.append(rollout(env, policy, env_pre, env_post, pre, post, seeds=[0]))
    finally:
        env.close()
    actions = runs[0]["action"]
    assert tuple(actions.shape) == (1, 6, 4) and torch.isfinite(actions).all()
    assert not torch.equal(actions[0, 0], actions[0, 4])  # a second chunk was predicted
    # reset() and the seed make it reproducible (Meta-World's reset leaves ~1e-5 of its own)
    torch.testing.assert_close(actions, runs[1]["action"], rtol=0, atol=1e-3)


def test_load_policy_refuses_another_policy_type(tmp_path):
    folder = tmp_path / "act"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"type": "act"}))
    with pytest.raises(Wam4dError, match="not one that `wam4d export` wrote"):
        load_policy(folder)


DISCOVER = """
import sys
import lerobot.configs.policies as policies
from lerobot.configs import parser
from lerobot.configs.eval import EvalPipelineConfig
from lerobot.utils.import_utils import register_third_party_plugins
assert "wam4d" not in policies.PreTrainedConfig.get_known_choices()
register_third_party_plugins()  # what lerobot-eval's main() runs before it parses
sys.argv = ["lerobot-eval", "--policy.path=" + sys.argv[1], "--env.type=metaworld",
            "--env.task=reach-v3", "--eval.n_episodes=1", "--eval.batch_size=1"]


@parser.wrap()
def parse(cfg: EvalPipelineConfig) -> EvalPipelineConfig:
    return cfg


cfg = parse()
print("PARSED", type(cfg.policy).__module__, type(cfg.policy).__name__)
"""


def test_lerobot_finds_the_installed_plugin_by_itself(exported, tmp_path):
    """The README's ``lerobot-eval`` line without any discover argument, in a fresh interpreter:
    the distribution ``lerobot_policy_wam4d`` is installed, and LeRobot's own plugin discovery
    imports it and registers the ``wam4d`` type before the folder is parsed."""
    import importlib.metadata
    import subprocess
    import sys

    assert importlib.metadata.distribution("lerobot_policy_wam4d").metadata["Name"] == (
        "lerobot_policy_wam4d")
    out = subprocess.run([sys.executable, "-c", DISCOVER, str(exported)], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "PARSED lerobot_policy_wam4d.configuration_wam4d Wam4dConfig" in out.stdout


def test_lerobot_evals_command_line_reads_the_folder(exported, monkeypatch):
    """The arguments the README gives lerobot-eval, parsed by lerobot's own parser. The plugin is
    named as ``--env.discover_packages_path``: lerobot 0.4.4's EvalPipelineConfig hands every
    ``--policy.*`` argument of sys.argv to the policy config read from ``--policy.path``, so
    ``--policy.discover_packages_path`` is refused there as an unknown field."""
    from lerobot.configs import parser
    from lerobot.configs.eval import EvalPipelineConfig

    from lerobot_policy_wam4d.configuration_wam4d import Wam4dConfig

    @parser.wrap()
    def parse(cfg: EvalPipelineConfig) -> EvalPipelineConfig:
        return cfg

    args = [f"--policy.path={exported}", "--policy.n_action_steps=2", "--env.type=metaworld",
            "--env.task=reach-v3", "--eval.n_episodes=1", "--eval.batch_size=1"]
    monkeypatch.setattr("sys.argv", ["lerobot-eval", *args,
                                     "--env.discover_packages_path=lerobot_policy_wam4d"])
    cfg = parse()
    assert isinstance(cfg.policy, Wam4dConfig) and Path(cfg.policy.pretrained_path) == exported
    assert cfg.policy.n_action_steps == 2 and cfg.policy.image_transform == "rot180"
    assert cfg.env.task == "reach-v3"
    monkeypatch.setattr("sys.argv", ["lerobot-eval", *args,
                                     "--policy.discover_packages_path=lerobot_policy_wam4d"])
    with pytest.raises(SystemExit):  # lerobot 0.4.4: see above
        parse()
