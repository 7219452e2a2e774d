"""eval.policy=lerobot: a tiny Diffusion Policy trained by `lerobot-train` itself on a tiny wam4d
dataset (camera + proprioception, no privileged state), run through wam4d's rollouts and
perturbation suite: records, identity, same seed -> same episodes, clear refusals."""

import copy
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fixtures_collect import tiny_collect_config

from wam4d.analysis.run import evaluate
from wam4d.cli.commands import main
from wam4d.config import EvalConfig
from wam4d.errors import Wam4dError
from wam4d.eval.episode import act_seed
from wam4d.eval.lerobot_policy import (
    anchor_features_json,
    load_lerobot_policy,
    model_folder_name,
    training_dataset,
)
from wam4d.eval.rollout import read_episodes
from wam4d.eval.runner import prepare

CAM = "observation.images.corner3"
SIZE = 64
# Timing fields of an episode record; everything else is a function of the episode's seed.
CLOCKS = ("seconds", "policy_seconds")


@pytest.fixture(scope="module")
def anchor(tmp_path_factory) -> Path:
    """A lerobot-train output directory: 2 optimisation steps of a tiny U-Net on one reach-v3 demo."""
    from wam4d.collect.job import collect

    root = tmp_path_factory.mktemp("lerobot")
    dataset = root / "dataset"
    collect(tiny_collect_config(dataset, tasks=("reach-v3",), episodes_per_task=1, image_size=SIZE,
                                workers=1, sidecar=False, horizon=60))
    out = root / "anchor"
    cmd = [str(Path(sys.executable).with_name("lerobot-train")), "--policy.type=diffusion",
           "--dataset.repo_id=wam4d/metaworld", f"--dataset.root={dataset}", "--dataset.video_backend=pyav",
           f"--policy.input_features={anchor_features_json(CAM, [3, SIZE, SIZE], 8)}",
           "--policy.vision_backbone=resnet18", "--policy.crop_shape=[56,56]",
           "--policy.down_dims=[32,64]", "--policy.diffusion_step_embed_dim=32",
           "--policy.spatial_softmax_num_keypoints=8", "--policy.horizon=8", "--policy.n_action_steps=4",
           "--policy.drop_n_last_frames=3", "--policy.noise_scheduler_type=DDIM",
           "--policy.num_inference_steps=3", "--policy.device=cpu", "--policy.push_to_hub=false",
           "--wandb.enable=false", "--batch_size=4", "--num_workers=0", "--steps=2", "--save_freq=2",
           "--eval_freq=0", "--seed=0", f"--output_dir={out}"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return out


def lerobot_cfg(tmp_path: Path, checkpoint: Path, **kw) -> EvalConfig:
    base = dict(policy="lerobot", checkpoint=str(checkpoint), output=str(tmp_path / "eval"),
                episodes_per_task=2, horizon=12, workers=1, videos_per_condition=0, suite=("noise",))
    base.update(kw)
    return EvalConfig(**base)


def records(out: Path, model: str) -> list[dict]:
    eps = [e for cond in ("clean", "noise") for e in read_episodes(out / "suite" / model / cond)]
    return sorted(({k: v for k, v in e.items() if k not in CLOCKS} for e in eps),
                  key=lambda e: (e["condition"], e["episode"]))


def test_lerobot_policy_runs_the_suite_reproducibly(tmp_path, anchor, capsys):
    folder = anchor / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((folder / "config.json").read_text())
    assert set(config["input_features"]) == {CAM, "observation.state"}  # no privileged state
    assert model_folder_name(folder) == model_folder_name(anchor) == "anchor"

    ctx = prepare(lerobot_cfg(tmp_path, anchor))
    assert ctx.tasks == ("reach-v3",) and ctx.info.image_size == SIZE and ctx.info.camera == "corner3"
    assert ctx.info.dataset_root and ctx.info.demo_seeds["reach-v3"]  # from train_config.json
    weights = hashlib.sha256((folder / "model.safetensors").read_bytes()).hexdigest()
    assert ctx.info.identity["kind"] == "lerobot" and ctx.info.identity["sha256"] == weights
    assert ctx.info.identity["step"] == 2 and ctx.info.identity["type"] == "diffusion"

    evaluate(lerobot_cfg(tmp_path, anchor), "suite")
    first = records(tmp_path / "eval", "anchor")
    assert [(e["condition"], e["episode"]) for e in first] == [("clean", 0), ("clean", 1), ("noise", 0),
                                                                 ("noise", 1)]
    assert all(e["length"] == e["decisions"] == 12 for e in first)  # asked every step (chunk 1)
    run = json.loads((tmp_path / "eval" / "suite" / "anchor" / "run.json").read_text())
    assert run["policy_identity"]["sha256"] == weights
    assert "| anchor |" in (tmp_path / "eval" / "suite" / "suite.md").read_text()

    # the same seeds again, from the CLI, from the pretrained_model folder, with two environments
    # in lockstep (each slot has its own copy of the policy's queues): the same episodes
    again = tmp_path / "again"
    assert main(["eval", "suite", "--eval.policy=lerobot", f"--eval.checkpoint={folder}",
                 f"--eval.output={again}", "--eval.episodes_per_task=2", "--eval.horizon=12",
                 "--eval.workers=1", "--eval.batch_envs=2", "--eval.videos_per_condition=0",
                 "--eval.suite=[noise]"]) == 0, capsys.readouterr().err
    assert records(again, "anchor") == first


def test_lerobot_actions_follow_the_seed(anchor):
    policy = load_lerobot_policy(anchor)
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    state = rng.normal(size=8).astype(np.float32)

    def episode(seed: int, p=policy) -> np.ndarray:
        p.reset(task="reach-v3", seed=seed)
        return np.concatenate([p.act(image, state, "reach the goal position", flow_steps=1,
                                     seed=act_seed(seed, k)) for k in range(6)])

    a = episode(7)
    assert a.shape == (6, 4) and a.dtype == np.float32 and np.isfinite(a).all()
    np.testing.assert_array_equal(episode(7), a)
    np.testing.assert_array_equal(episode(7, copy.deepcopy(policy)), a)
    assert not np.array_equal(episode(8), a)


def test_privileged_inputs_and_missing_files_are_refused(tmp_path, anchor, capsys):
    folder = anchor / "checkpoints" / "last" / "pretrained_model"
    privileged = tmp_path / "privileged"
    shutil.copytree(folder, privileged)
    doc = json.loads((privileged / "config.json").read_text())
    doc["input_features"]["observation.environment_state"] = {"type": "ENV", "shape": [39]}
    (privileged / "config.json").write_text(json.dumps(doc))
    with pytest.raises(Wam4dError, match=r"config.json: the policy reads observation.environment_state"
                       r".*--policy.input_features='\{\"observation.images.corner3\""):
        prepare(lerobot_cfg(tmp_path, privileged))

    with pytest.raises(Wam4dError, match="eval.checkpoint: .*nowhere not found"):
        prepare(lerobot_cfg(tmp_path, tmp_path / "nowhere"))
    with pytest.raises(Wam4dError, match="has no config.json"):
        prepare(lerobot_cfg(tmp_path, tmp_path))
    no_weights = tmp_path / "no_weights"
    shutil.copytree(folder, no_weights)
    (no_weights / "model.safetensors").unlink()
    with pytest.raises(Wam4dError, match="no_weights lacks model.safetensors"):
        prepare(lerobot_cfg(tmp_path, no_weights))
    assert main(["eval", "--eval.policy=lerobot", f"--eval.checkpoint={tmp_path / 'nowhere'}"]) == 2
    assert "eval.checkpoint:" in capsys.readouterr().err
    with pytest.raises(Wam4dError, match="reads the block tokens of a wam4d checkpoint"):
        evaluate(lerobot_cfg(tmp_path, folder), "probe")


def test_training_dataset_is_found_from_where_lerobot_train_ran(tmp_path):
    """train_config.json keeps a relative dataset root as given; it is found beside the run."""
    work = tmp_path / "work"
    folder = work / "runs" / "anchor" / "checkpoints" / "000010" / "pretrained_model"
    folder.mkdir(parents=True)
    (work / "data" / "ds").mkdir(parents=True)
    (folder / "train_config.json").write_text(json.dumps(
        {"dataset": {"repo_id": "wam4d/metaworld", "root": "data/ds"}, "output_dir": "runs/anchor"}))
    assert training_dataset(folder) == str(work / "data" / "ds")
    assert model_folder_name(folder) == "anchor-000010"
    shutil.rmtree(work / "data")
    with pytest.raises(Wam4dError, match="training dataset data/ds is not at .*; set eval.dataset"):
        training_dataset(folder)
