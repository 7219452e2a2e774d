"""train.trainer=lerobot and eval.policy=lerobot: a tiny Diffusion Policy trained by `lerobot-train`
itself on a tiny wam4d dataset (camera + proprioception, no privileged state), run through wam4d's
rollouts and perturbation suite: the run's record and resume, identity, same seed -> same
episodes, clear refusals."""

import copy
import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from fixtures_collect import tiny_collect_config
from fixtures_lerobot import TINY_LEROBOT_ARGS

from wam4d.analysis.run import evaluate
from wam4d.cli.commands import main
from wam4d.config import EvalConfig, TrainConfig
from wam4d.errors import Wam4dError
from wam4d.eval.episode import act_seed
from wam4d.eval.lerobot_policy import (
    load_lerobot_policy,
    model_folder_name,
    training_dataset,
)
from wam4d.eval.rollout import read_episodes
from wam4d.eval.runner import prepare
from wam4d.outputs import claim_output
from wam4d.train.trainer import train

CAM = "observation.images.corner3"
SIZE = 64
# Timing fields of an episode record; everything else is a function of the episode's seed.
CLOCKS = ("seconds", "policy_seconds")


def anchor_config(dataset: Path, output: Path, **kw) -> TrainConfig:
    base = dict(trainer="lerobot", dataset=str(dataset), output=str(output), steps=2, batch_size=4,
                num_workers=0, ckpt_every=2, log_every=1, seed=0, lerobot_args=TINY_LEROBOT_ARGS)
    return TrainConfig(**{**base, **kw})


def pretrained(run: Path) -> Path:
    return run / "lerobot" / "checkpoints" / "last" / "pretrained_model"


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    from wam4d.collect.job import collect

    dataset = tmp_path_factory.mktemp("lerobot") / "dataset"
    collect(tiny_collect_config(dataset, tasks=("reach-v3",), episodes_per_task=1, image_size=SIZE,
                                workers=1, sidecar=False, horizon=60))
    return dataset


@pytest.fixture(scope="module")
def anchor(tiny_dataset) -> Path:
    """A `wam4d train --train.trainer=lerobot` run: lerobot-train itself, 2 optimisation steps of a
    tiny U-Net on one reach-v3 demo (camera + proprioception, no privileged state)."""
    out = tiny_dataset.parent / "anchor"
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    train(anchor_config(tiny_dataset, out))
    return out


def test_anchor_run_records_what_lerobot_train_was_given(tmp_path, tiny_dataset, anchor):
    record = json.loads((anchor / "anchor.json").read_text())
    cmd = record["sittings"][0]["command"]
    assert Path(cmd[0]).name == "lerobot-train" and "--steps=2" in cmd and "--seed=0" in cmd
    assert "--policy.down_dims=[32, 64]" in cmd and "--policy.vision_backbone=resnet18" in cmd
    # resized to the WAM's input (train.image_size, 64 by default), then cropped to 7/8 of it
    assert "--policy.resize_shape=[64, 64]" in cmd and "--policy.crop_ratio=0.875" in cmd
    config = json.loads((pretrained(anchor) / "config.json").read_text())
    assert config["resize_shape"] == [64, 64] and config["crop_shape"] == [56, 56]
    assert set(record["inputs"]) == {CAM, "observation.state"}  # the privileged state stays out
    assert record["inputs"][CAM]["shape"] == [3, SIZE, SIZE] and record["steps"] == 2
    from safetensors.torch import load_file

    weights = load_file(str(pretrained(anchor) / "model.safetensors"))
    assert record["parameters"] == sum(t.numel() for t in weights.values()) > 0
    metrics = [json.loads(x) for x in (anchor / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in metrics] == [1, 2] and all(m["loss/action"] > 0 for m in metrics)
    assert "stage: train" in (anchor / "train_config.yaml").read_text()

    # finished: a resume runs nothing more; without --resume the used folder is refused
    before = (anchor / "anchor.json").read_text()
    assert train(anchor_config(tiny_dataset, anchor), resume=True) == {}
    assert (anchor / "anchor.json").read_text() == before
    with pytest.raises(Wam4dError, match="already holds a run; pass --resume"):
        train(anchor_config(tiny_dataset, anchor))

    # a setting that defines the result cannot change on --resume; nothing is written then
    with pytest.raises(Wam4dError, match=r"--resume: .* train.seed: 0 -> 1"):
        train(anchor_config(tiny_dataset, anchor, seed=1), resume=True)
    assert (anchor / "anchor.json").read_text() == before

    # a run folder of the WAM is not continued (nor emptied) as an anchor
    wam_run = tmp_path / "wam_run"
    claim_output(wam_run, "train")
    (wam_run / "train_config.yaml").write_text("stage: train\nconfig: {}\nrun: {}\n")
    (wam_run / "metrics.jsonl").write_text('{"step": 20}\n')
    with pytest.raises(Wam4dError, match="cannot be continued as a train.trainer=lerobot run"):
        train(anchor_config(tiny_dataset, wam_run), resume=True)
    assert (wam_run / "metrics.jsonl").read_text() == '{"step": 20}\n'

    # the run's own options are planned from train.*; a subset of the state cannot be fed
    for bad, match in [({"lerobot_args": {"policy.device": "cuda"}}, "train.lerobot_args: policy.device "
                        "is set from train"),
                       ({"lerobot_args": {"steps": 9}}, "train.lerobot_args: steps is set from train"),
                       ({"lerobot_args": {"rename_map": {"observation.environment_state": "observation.state"}}},
                        "train.lerobot_args: rename_map is not an option of the policy"),
                       ({"state_dims": (0, 1, 2, 3)}, "train.state_dims: .* cannot be given to lerobot-train"),
                       ({"state_key": "observation.environment_state"},
                        "train.state_key: 'observation.environment_state' cannot be given to lerobot-train")]:
        with pytest.raises(Wam4dError, match=match):
            train(anchor_config(tiny_dataset, tmp_path / "bad", **bad))


def test_anchor_continues_from_its_last_checkpoint(tmp_path, tiny_dataset):
    out = tmp_path / "run"
    train(anchor_config(tiny_dataset, out, steps=1, ckpt_every=1))
    step_json = out / "lerobot" / "checkpoints" / "last" / "training_state" / "training_step.json"
    assert json.loads(step_json.read_text())["step"] == 1
    # --resume with more steps: lerobot-train continues from step 1 (its optimiser and schedule)
    train(anchor_config(tiny_dataset, out, steps=2, ckpt_every=1), resume=True)
    record = json.loads((out / "anchor.json").read_text())
    assert [s["from_step"] for s in record["sittings"]] == [0, 1]
    resumed = record["sittings"][1]["command"]
    assert resumed[1:3] == [f"--config_path={pretrained(out) / 'train_config.json'}", "--resume=true"]
    assert "--steps=2" in resumed and f"--output_dir={(out / 'lerobot').resolve()}" in resumed
    assert json.loads(step_json.read_text())["step"] == 2
    assert [json.loads(x)["step"] for x in (out / "metrics.jsonl").read_text().splitlines()] == [1, 2]
    # a start that left no checkpoint begins again, in place of its own lerobot folder
    shutil.rmtree(out / "lerobot" / "checkpoints")
    train(anchor_config(tiny_dataset, out, steps=1, ckpt_every=1), resume=True)
    assert json.loads(step_json.read_text())["step"] == 1
    assert json.loads((out / "anchor.json").read_text())["sittings"][-1]["from_step"] == 0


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
    folder = pretrained(anchor)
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
    folder = pretrained(anchor)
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
