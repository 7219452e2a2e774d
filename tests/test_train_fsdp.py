"""train.parallel: fsdp (FSDP2) under torchrun and activation checkpointing.

Two CPU processes (gloo) train the tiny preset with DDP and with FSDP on the same
batches; a sharded run is resumed half-way and must match the straight one bit
for bit; its consolidated checkpoint loads as a Policy.
"""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist
from fixtures_train import tiny_train_config

from wam4d.config import load_pipeline
from wam4d.configtools import ConfigError
from wam4d.errors import Wam4dError
from wam4d.models import checkpoint as ck
from wam4d.models.blocks import BlockCapture
from wam4d.models.wam_dit import build_wam_dit
from wam4d.train import parallel

KEYS = ("loss/total", "loss/latent", "loss/action", "loss/motion", "loss/dest", "grad_norm",
        "val/total", "val/motion", "val/dest")
# DDP and FSDP average the same gradients, but FSDP reduce-scatters them and sums the
# squares for the clipping norm shard by shard: float32 rounding in another order, so
# after the first update the runs agree to rounding, not bit for bit.
RTOL = 1e-5

SCRIPT = """
import dataclasses, json, sys
from pathlib import Path
sys.path.insert(0, {tests!r})
import torch.distributed as dist
from fixtures_train import tiny_train_config
from wam4d.train.trainer import Trainer

out, ds, cache = Path({out!r}), {dataset!r}, {cache!r}
# two micro-batches per step: DDP skips the gradient sync of the first, FSDP reduce-scatters both
kw = dict(steps=4, batch_size=2, grad_accum=2, log_every=1, ckpt_every=2, val_every=2)
Trainer(tiny_train_config(out / "ddp", ds, cache, **kw)).fit()
straight = Trainer(tiny_train_config(out / "fsdp", ds, cache, parallel="fsdp", keep_last=1, **kw))
straight.fit()
cfg = tiny_train_config(out / "split", ds, cache, parallel="fsdp", activation_checkpointing=True, **kw)
Trainer(cfg).fit(until=2)
# recomputation does not change the arithmetic, so it may be switched off on resume
resumed = Trainer(dataclasses.replace(cfg, activation_checkpointing=False), resume=True)
start = resumed.step_idx
resumed.fit()
local = sum(p.to_local().numel() for p in straight.model.parameters())
doc = {{"rank": straight.rank, "world": straight.world, "local": local, "start": start,
        "total": straight.parts.meta["params"]}}
(out / f"rank{{straight.rank}}.json").write_text(json.dumps(doc))
dist.destroy_process_group()
"""


def metrics(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def fsdp_runs(tmp_path_factory, tiny_dataset, train_cache) -> Path:
    out = tmp_path_factory.mktemp("fsdp")
    script = out / "fsdp_train.py"
    script.write_text(SCRIPT.format(tests=str(Path(__file__).parent), out=str(out),
                                    dataset=str(tiny_dataset), cache=str(train_cache)))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WAM4D_QUIET": "1"}
    res = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                          "--nproc_per_node=2", str(script)],
                         env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return out


def test_fsdp_shards_and_matches_ddp_alignment_included(fsdp_runs):
    ranks = [json.loads((fsdp_runs / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [d["world"] for d in ranks] == [2, 2]
    total = ranks[0]["total"]
    assert sum(d["local"] for d in ranks) == total  # each parameter lives on one rank...
    assert all(d["local"] < 0.6 * total for d in ranks)  # ...and each rank holds about half
    ddp, fsdp = metrics(fsdp_runs / "ddp"), metrics(fsdp_runs / "fsdp")
    assert [m["step"] for m in fsdp] == [1, 2, 3, 4]  # rank 0 writes, once per step
    # step 1 runs the same weights on the same batch: the hook on the aligned block
    # captured the same tokens under sharding, so every loss term is the same number
    assert all(fsdp[0][k] == ddp[0][k] for k in KEYS[:5])
    assert fsdp[0]["loss/motion"] > 0 and fsdp[0]["loss/dest"] > 0
    for a, b in zip(ddp, fsdp, strict=True):
        for k in KEYS:
            if k in a:
                assert b[k] == pytest.approx(a[k], rel=RTOL), (a["step"], k)
    assert "grad/align_ratio" in ddp[0] and "grad/align_ratio" not in fsdp[0]  # not measured


def test_fsdp_resume_is_bit_exact_and_checkpoints_are_sharded(fsdp_runs):
    straight, split = fsdp_runs / "fsdp", fsdp_runs / "split"
    assert json.loads((fsdp_runs / "rank0.json").read_text())["start"] == 2
    assert [[m.get(k) for k in KEYS] for m in metrics(straight)] == \
        [[m.get(k) for k in KEYS] for m in metrics(split)]
    a, b = ck.load_checkpoint(straight), ck.load_checkpoint(split)
    for part in ("model", "ema", "aligner"):
        assert a[part].keys() == b[part].keys()
        assert all(torch.equal(a[part][k], b[part][k]) for k in a[part]), part
    # every shard (model, aligner, AdamW moments, EMA) byte for byte (.metadata names its path)
    shard_files = [{k: v for k, v in s["sharded"]["sha256"].items() if k.endswith(".distcp")}
                   for s in (a, b)]
    assert shard_files[0] == shard_files[1] and len(shard_files[0]) == 2
    assert a["optimizer"] is None and a["sharded"]["world"] == 2
    assert a["config"]["parallel"] == "fsdp" and b["config"]["activation_checkpointing"] is False
    assert "  parallel: fsdp\n" in (straight / "train_config.yaml").read_text()
    shards = straight / "checkpoints" / "step_0000004.dcp"
    assert {".metadata", "__0_0.distcp", "__1_0.distcp"} <= set(a["sharded"]["sha256"])
    assert sorted(p.name for p in shards.iterdir()) == sorted(a["sharded"]["sha256"])
    assert not (straight / "checkpoints" / "step_0000002.dcp").exists()  # keep_last = 1
    assert (split / "checkpoints" / "step_0000002.dcp").is_dir()
    # the consolidated weights are whole tensors, DDP's up to rounding: AdamW divides by the
    # root of tiny second moments, so rounding moves a weight by ~1e-6 here (lr 1e-3, 4 steps)
    d = ck.load_checkpoint(fsdp_runs / "ddp")
    for k, v in d["model"].items():
        assert a["model"][k].shape == v.shape
        torch.testing.assert_close(a["model"][k], v, rtol=1e-4, atol=1e-5)


def test_fsdp_checkpoint_loads_as_a_policy(fsdp_runs):
    from wam4d.models.policy import load_policy

    run = fsdp_runs / "split"
    policy = load_policy(run)
    state = ck.load_checkpoint(run)
    assert policy.step == 4
    weights = policy.model.state_dict()
    assert all(torch.equal(weights[k], state["ema"][k]) for k in weights)  # the EMA weights
    assert not all(torch.equal(state["model"][k], state["ema"][k]) for k in weights)
    image = np.zeros((*policy.dataset_hw, 3), np.uint8)
    chunk = policy.act(image, np.zeros(policy.state_dim, np.float32), policy.instructions[0],
                       flow_steps=2, seed=0)
    assert chunk.shape == (policy.action_chunk, policy.action_dim) and np.isfinite(chunk).all()


def test_fsdp_resume_checks_shards_and_reshards_to_one_process(fsdp_runs, tmp_path):
    import shutil

    from wam4d.train.trainer import Trainer

    run = tmp_path / "run"
    shutil.copytree(fsdp_runs / "split", run)
    cfg = tiny_train_config(run, Path(ck.load_checkpoint(run)["config"]["dataset"]),
                            ck.load_checkpoint(run)["config"]["cache"], steps=4, batch_size=2,
                            grad_accum=2, log_every=1, ckpt_every=2, val_every=2, parallel="fsdp")
    try:
        with pytest.raises(Wam4dError, match=r"train\.parallel: 'fsdp' -> 'ddp'"):
            Trainer(dataclasses.replace(cfg, parallel="ddp"), resume=True)
        shard = run / "checkpoints" / "step_0000004.dcp" / "__1_0.distcp"
        data = bytearray(shard.read_bytes())
        data[len(data) // 2] ^= 0xFF
        shard.write_bytes(bytes(data))
        with pytest.raises(Wam4dError, match=r"__1_0\.distcp \(changed\).*delete step_0000004\.pt"):
            Trainer(cfg, resume=True)
        data[len(data) // 2] ^= 0xFF
        shard.write_bytes(bytes(data))
        trainer = Trainer(cfg, resume=True)  # two ranks' shards read by one process
        assert trainer.step_idx == 4
        whole = parallel.full_state(trainer.model.state_dict())
        saved = ck.load_checkpoint(run)["model"]
        assert all(torch.equal(whole[k], saved[k]) for k in saved)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


def test_activation_checkpointing_saves_less_and_changes_nothing():
    def run(recompute: bool) -> tuple[list[torch.Tensor], int, int]:
        torch.manual_seed(0)
        model = build_wam_dit("tiny", image_h=16, image_w=16, future_frames=2, text_dim=16)
        if recompute:
            assert parallel.checkpoint_blocks(model) == ["blocks.0", "blocks.1"]
        calls = []
        capture = BlockCapture(model, "blocks.1", select=model.video_tokens)
        model.blocks[1].register_forward_hook(lambda *_: calls.append(1))
        g = torch.Generator().manual_seed(1)
        n, p = model.n_frame, model.patch_dim
        args = (torch.randn(3, n, p, generator=g), torch.randn(3, 2, n, p, generator=g),
                torch.randn(3, 8, 4, generator=g), torch.randn(3, 8, generator=g),
                torch.randn(3, 16, generator=g), torch.rand(3, generator=g))
        saved = []
        with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t.numel()) or t,
                                                      lambda t: t):
            video, action = model(*args)
        loss = video.square().mean() + action.square().mean() + capture.pop().square().mean()
        loss.backward()
        grads = [x.grad for x in model.parameters()]
        return grads, sum(saved), len(calls)

    plain, plain_saved, plain_calls = run(False)
    again, saved, calls = run(True)
    assert all(torch.equal(a, b) for a, b in zip(plain, again, strict=True))
    assert saved < 0.7 * plain_saved  # the blocks' activations are recomputed, not kept
    assert plain_calls == calls == 1  # the capture hook ran once, not again in backward


def test_parallel_options_are_checked():
    with pytest.raises(ConfigError, match=r"train\.parallel: 'zero' is not one of 'ddp', 'fsdp'"):
        load_pipeline(None, ["--train.parallel=zero"])
    cfg = load_pipeline(None, ["--train.parallel=fsdp", "--train.activation_checkpointing=true"])
    assert cfg.train.parallel == "fsdp" and cfg.train.activation_checkpointing
    with pytest.raises(ConfigError, match=r"train\.activation_checkpointing: cannot find the blocks "
                                          r"of Linear.*block_names\(\)"):
        parallel.checkpoint_blocks(torch.nn.Linear(2, 2))
