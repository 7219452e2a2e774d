"""``train.trainer=lerobot``: LeRobot's own Diffusion Policy, trained by ``lerobot-train``.

An anchor that no one here wrote: ``lerobot-train`` (lerobot's trainer, model and data loader)
runs on the run's dataset with its steps, batch size, seed and loader workers. The policy sees
the run's camera at the dataset's resolution and the proprioceptive state: lerobot-train gets
``--policy.input_features`` naming those two alone, so the simulator's privileged object state
that wam4d datasets record (``privileged.environment_state``; ``observation.environment_state``
in datasets collected before it moved) is never an input, and
``eval.policy=lerobot`` refuses a policy that reads it. The WAM's own settings (preset, lr,
schedule, EMA) do not apply: the anchor keeps LeRobot's Diffusion Policy preset (AdamW 1e-4,
cosine schedule) apart from the CPU-sized network below, which ``train.lerobot_args`` overrides.

``train.output`` holds wam4d's marker, ``train_config.yaml``, ``metrics.jsonl`` (the loss and
step time lerobot logs), ``lerobot_train.log``, ``anchor.json`` (the command, lerobot's version,
the parameter count, the wall time) and ``lerobot/``: lerobot-train's own output directory,
which ``eval.policy=lerobot --eval.checkpoint=<train.output>`` evaluates. An interrupted run
continues from lerobot's last checkpoint (``--resume``; checkpoints every ``train.ckpt_every``).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from wam4d.config import TrainConfig
from wam4d.errors import Wam4dError
from wam4d.outputs import claim_output, prepare_output
from wam4d.progress import bar, get_logger
from wam4d.provenance import write_json_atomic, write_resolved_config

log = get_logger("wam4d.train")

LEROBOT_DIR = "lerobot"
STATE_KEY = "observation.state"  # the state feature LeRobot policies read (and eval gives them)
LOG_FILE = "lerobot_train.log"
RECORD_FILE = "anchor.json"
# Diffusion Policy sized for a 2-core CPU (its default U-Net and encoder have 265 M parameters, a
# step of batch 8 takes 5.4 s here): a ResNet-18 encoder on crops of 7/8 of the image (56 px of
# the 64 px the WAM sees; the image is first resized to train.image_size, as the WAM's is), a
# three-level U-Net, DDIM with 10 steps at inference, a short warm-up.
ANCHOR_DEFAULTS: dict[str, Any] = {
    "policy.type": "diffusion",
    "policy.vision_backbone": "resnet18",
    "policy.crop_ratio": 0.875,
    "policy.down_dims": [64, 128, 256],
    "policy.diffusion_step_embed_dim": 64,
    "policy.noise_scheduler_type": "DDIM",
    "policy.num_inference_steps": 10,
    "policy.scheduler_warmup_steps": 100,
}
# What the run sets itself (from train.*): lerobot_args may not give them.
PLANNED = {"dataset.repo_id", "dataset.root", "dataset.video_backend", "policy.input_features",
           "policy.device", "policy.push_to_hub", "steps", "batch_size", "seed", "num_workers",
           "save_freq", "log_freq", "eval_freq", "output_dir", "resume", "config_path", "job_name",
           "wandb.enable"}
# lerobot-train options the anchor may set (others could feed it other inputs, e.g. rename_map)
ALLOWED = ("policy.", "optimizer.", "scheduler.", "use_policy_training_preset")
_METRIC = re.compile(r"\b(loss|grdn|lr|updt_s|data_s):(-?inf|nan|[-+0-9.eE]+)")


def lerobot_args(cfg: TrainConfig) -> dict[str, Any]:
    """The anchor's lerobot-train options: the defaults (for a Diffusion Policy) and
    ``train.lerobot_args`` over them; planned options are refused, naming the field."""
    return anchor_options(cfg.lerobot_args)


def anchor_options(lerobot_args: dict[str, Any] | None) -> dict[str, Any]:
    """:func:`lerobot_args` of a ``train.lerobot_args`` value."""
    given = dict(lerobot_args or {})
    for key in given:
        if not isinstance(key, str) or not re.fullmatch(r"[A-Za-z_][\w.]*", key):
            raise Wam4dError(f"train.lerobot_args: {key!r} is not a lerobot-train option "
                             "(dotted names such as policy.down_dims)")
    planned = sorted(k for k in given if k in PLANNED)
    if planned:
        raise Wam4dError(f"train.lerobot_args: {planned[0]} is set from train.* (dataset, camera, "
                         "steps, batch_size, seed, num_workers, ckpt_every, output); remove it")
    other = sorted(k for k in given if not k.startswith(ALLOWED))
    if other:
        raise Wam4dError(f"train.lerobot_args: {other[0]} is not an option of the policy, optimiser or "
                         "scheduler (policy.*, optimizer.*, scheduler.*); the anchor's data and inputs "
                         "are set from train.*")
    kind = str(given.get("policy.type", "diffusion"))
    base = ANCHOR_DEFAULTS if kind == "diffusion" else {"policy.type": kind}
    return {**base, **given}


def resize_shape(cfg: TrainConfig, frame_hw: tuple[int, int]) -> list[int]:
    """The image size the WAM of ``cfg`` sees: ``train.image_size`` high, the aspect kept."""
    h, w = frame_hw
    return [cfg.image_size, max(1, round(cfg.image_size * w / h))]


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    return str(v)


def anchor_features_json(image_key: str, shape: list[int], state_dim: int) -> str:
    """The ``--policy.input_features`` value that gives lerobot-train only the camera and the
    proprioceptive state (the policy inputs ``eval.policy=lerobot`` accepts)."""
    feats = {image_key: {"type": "VISUAL", "shape": list(shape)},
             STATE_KEY: {"type": "STATE", "shape": [state_dim]}}
    return json.dumps(feats)


def dataset_inputs(cfg: TrainConfig) -> tuple[str, str, list[int]]:
    """The dataset's repo id, ``--policy.input_features`` (the run's camera at the dataset's
    resolution and the whole state feature, nothing else) and the size the image is resized to."""
    from wam4d.store.episodes import inspect_dataset

    if cfg.state_dims:
        raise Wam4dError(f"train.state_dims: {list(cfg.state_dims)} cannot be given to lerobot-train, "
                         "which feeds the whole state feature; use [] with train.trainer=lerobot")
    if cfg.state_key != STATE_KEY:
        raise Wam4dError(f"train.state_key: {cfg.state_key!r} cannot be given to lerobot-train, whose "
                         f"policies read the state from {STATE_KEY!r} (and wam4d's rollouts give it there); "
                         f"use {STATE_KEY} with train.trainer=lerobot")
    info = inspect_dataset(cfg.dataset, cfg.camera, cfg.state_key, cfg.action_key)
    h, w = info.frame_hw
    return info.repo_id, anchor_features_json(info.camera, [3, h, w], info.state_dim), \
        resize_shape(cfg, info.frame_hw)


def command(cfg: TrainConfig, out: Path, *, resume_from: Path | None = None) -> list[str]:
    """The lerobot-train command line of the run (``resume_from``: a checkpoint's train config)."""
    exe = Path(sys.executable).with_name("lerobot-train")
    if not exe.exists():
        raise Wam4dError(f"train.trainer=lerobot: {exe} not found; install the project with "
                         "`make setup` (lerobot is a dependency)")
    device = cfg.device if cfg.device != "auto" else ("cuda" if _cuda() else "cpu")
    # what --resume may change (train.* fields declared resumable), given again on a resume
    resumable = {"policy.device": device, "steps": cfg.steps, "num_workers": cfg.num_workers,
                 "save_freq": min(cfg.ckpt_every, cfg.steps), "log_freq": cfg.log_every,
                 "output_dir": str((out / LEROBOT_DIR).resolve())}
    if resume_from is not None:  # lerobot's own record of the run, those settings over it
        return [str(exe), f"--config_path={resume_from}", "--resume=true",
                *(f"--{k}={_value(v)}" for k, v in resumable.items())]
    repo_id, features, size = dataset_inputs(cfg)
    # a Diffusion Policy is resized to the WAM's input size unless lerobot_args say otherwise
    given = lerobot_args(cfg)
    options = {**({"policy.resize_shape": size} if given["policy.type"] == "diffusion" else {}), **given}
    planned = {"dataset.repo_id": repo_id, "dataset.root": str(Path(cfg.dataset).resolve()),
               "dataset.video_backend": cfg.video_backend, "policy.input_features": features,
               "policy.push_to_hub": False, "batch_size": cfg.batch_size, "seed": cfg.seed,
               "eval_freq": 0, "wandb.enable": False, "job_name": out.name, **resumable}
    return [str(exe), *(f"--{k}={_value(v)}" for k, v in {**options, **planned}.items())]


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


def finished_step(out: Path) -> int:
    """The step of lerobot's last checkpoint in run folder ``out`` (0 when there is none)."""
    state = out / LEROBOT_DIR / "checkpoints" / "last" / "training_state" / "training_step.json"
    if not state.is_file():
        return 0
    return int(json.loads(state.read_text()).get("step", 0))


def parameter_count(out: Path) -> int:
    """Parameters of the last checkpoint's policy (from its safetensors header)."""
    from safetensors import safe_open

    weights = out / LEROBOT_DIR / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"
    total = 0
    with safe_open(str(weights), framework="pt") as f:
        for key in f.keys():
            n = 1
            for d in f.get_slice(key).get_shape():
                n *= int(d)
            total += n
    return total


def _run(cmd: list[str], out: Path, cfg: TrainConfig, start_step: int) -> dict[str, float]:
    """Run lerobot-train, its output into the log file, each logged line into metrics.jsonl."""
    env = {**os.environ, "HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE", "1")}
    last: dict[str, float] = {}
    step = start_step
    with open(out / LOG_FILE, "a") as logf, open(out / "metrics.jsonl", "a") as metrics, \
            bar(total=cfg.steps, initial=start_step, desc="train (lerobot)", unit="step") as pbar:
        logf.write(f"$ {' '.join(cmd)}\n")
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env=env, bufsize=1)
        assert proc.stdout is not None
        for line in proc.stdout:
            logf.write(line)
            found = dict(_METRIC.findall(line)) if "step:" in line else {}
            if "loss" in found:  # lerobot logs the steps that are multiples of log_every
                step = min(cfg.steps, (step // cfg.log_every + 1) * cfg.log_every)
                last = {"loss/total": float(found["loss"]), "loss/action": float(found["loss"]),
                        "time/step_s": float(found.get("updt_s", 0)) + float(found.get("data_s", 0))}
                metrics.write(json.dumps({"step": step, **last}) + "\n")
                metrics.flush()
                pbar.update(step - pbar.n)
                pbar.set_postfix(loss=f"{last['loss/action']:.4f}")
        code = proc.wait()
    if code != 0:
        tail = (out / LOG_FILE).read_text().splitlines()[-15:]
        raise Wam4dError(f"lerobot-train failed (exit {code}); its log: {out / LOG_FILE}\n" + "\n".join(tail))
    return last


def continuation(out: Path, cfg: TrainConfig) -> int:
    """The step the anchor run in ``out`` continues from (0: its start saved no checkpoint);
    refused, before anything is written, for a folder that is not such a run, for settings that
    differ from the run's, and for checkpoints without lerobot's ``last`` link."""
    import yaml

    from wam4d.configtools import to_dict
    from wam4d.outputs import marker_problem
    from wam4d.train.resume import RESUMABLE, recorded_config

    record = out / "train_config.yaml"
    doc = yaml.safe_load(record.read_text()) if record.is_file() else None
    why = marker_problem(out, "train") or (
        None if isinstance(doc, dict) and (doc.get("run") or {}).get("trainer") == "lerobot"
        else "its train_config.yaml does not record a lerobot anchor")
    if why:
        raise Wam4dError(f"train.output: {out} cannot be continued as a train.trainer=lerobot run: {why}; "
                         "choose another train.output (or --overwrite a run of this trainer)")
    saved, now = recorded_config(doc.get("config") or {}), to_dict(cfg)
    diffs = [k for k in now if k not in RESUMABLE and saved.get(k) != now[k]]
    if diffs:
        raise Wam4dError(f"--resume: {out} was trained with different "
                         + "; ".join(f"train.{k}: {saved.get(k)!r} -> {now[k]!r}" for k in diffs)
                         + "; use the same settings or start another run (--overwrite)")
    done = finished_step(out)
    steps_dir = out / LEROBOT_DIR / "checkpoints"
    if not done and steps_dir.is_dir() and any(steps_dir.iterdir()):
        raise Wam4dError(f"--resume: {steps_dir} holds checkpoints but no `last` link to the newest "
                         "(lerobot stopped while saving); link `last` to the newest complete one, or "
                         "--overwrite")
    return done


def train_lerobot(cfg: TrainConfig, *, resume: bool = False, overwrite: bool = False) -> dict[str, float]:
    """Train (or continue) the anchor of ``cfg``; returns the last logged metrics."""
    lerobot_args(cfg)  # bad settings fail before anything is written
    _, features, size = dataset_inputs(cfg)
    out = Path(cfg.output)
    continuing = prepare_output(cfg.output, "train.output", "train", {"train.dataset": cfg.dataset},
                                [cfg.dataset], resume=resume, overwrite=overwrite)
    from wam4d.store import dataset_id

    done = continuation(out, cfg) if continuing else 0
    ident = dataset_id.verify(cfg.dataset)  # lerobot reads only bytes verified against the record
    log.info("train.dataset: %d files verified", ident["num_files"])
    claim_output(out, "train")
    write_resolved_config(out, "train", cfg, extra={"run": {"trainer": "lerobot", "dataset": ident}})
    if continuing and not done and (out / LEROBOT_DIR).exists():
        shutil.rmtree(out / LEROBOT_DIR)  # its own start that saved no checkpoint: begin again
    if done >= cfg.steps:
        log.info("%s: lerobot-train finished all %d steps earlier", out, cfg.steps)
        return {}
    resume_from = (out / LEROBOT_DIR / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
                   if done else None)
    cmd = command(cfg, out, resume_from=resume_from)
    metrics = out / "metrics.jsonl"  # the lines of the steps the checkpoint holds (none afresh)
    kept = [x for x in (metrics.read_text().splitlines() if done and metrics.exists() else [])
            if x.strip() and json.loads(x)["step"] <= done]
    metrics.write_text("".join(x + "\n" for x in kept))
    start = time.time()
    last = _run(cmd, out, cfg, done)
    record_path = out / RECORD_FILE
    record = json.loads(record_path.read_text()) if done and record_path.exists() else {"sittings": []}
    record["sittings"].append({"command": cmd, "from_step": done, "seconds": round(time.time() - start, 1)})
    from importlib.metadata import version

    record.update({"lerobot": version("lerobot"), "parameters": parameter_count(out), "steps": cfg.steps,
                   "seconds": round(sum(s["seconds"] for s in record["sittings"]), 1),
                   "inputs": json.loads(features), "resize_shape": size,
                   "lerobot_args": lerobot_args(cfg)})
    write_json_atomic(record_path, record)
    return last


__all__ = ["ANCHOR_DEFAULTS", "anchor_features_json", "anchor_options", "command", "lerobot_args", "parameter_count", "train_lerobot"]
