"""The ``wan`` backbone under torchrun: 2 CPU processes (gloo), DDP and FSDP2, with the VAE's
latents encoded once (``store.latents``: each rank its share of the episodes).

The first step of a 2-process run computes, on rank 0, exactly what one process
computes on rank 0's windows with rank 0's noise; DDP keeps both ranks' weights
equal; FSDP2 (sharded per Wan block, activations recomputed) follows DDP's
curve to float32 rounding, and its consolidated checkpoint equals DDP's.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from fixtures_train import tiny_wan_config

from wam4d.config import StoreConfig
from wam4d.models import checkpoint as ck
from wam4d.train.align import module_hash
from wam4d.train.data import collate
from wam4d.train.step import draw_noise, noise_seed
from wam4d.train.trainer import Trainer

KEYS = ("loss/total", "loss/latent", "loss/action", "loss/motion", "loss/dest", "grad_norm")
RUN = dict(steps=3, batch_size=2, log_every=1, ckpt_every=3, val_every=100, ema=0.0)

SCRIPT = """
import json, sys
from pathlib import Path
sys.path.insert(0, {tests!r})
import torch.distributed as dist
from fixtures_train import tiny_wan_config
from wam4d.config import StoreConfig
from wam4d.train.align import module_hash
from wam4d.train.trainer import Trainer

out, ds, cache, run = Path({out!r}), {dataset!r}, {cache!r}, {run!r}
store = StoreConfig(latents=True, latents_dir=str(out / "latents"))  # each rank encodes its share
ddp = Trainer(tiny_wan_config(out / "ddp", ds, cache, **run), store=store)
first = next(iter(ddp.sampler))
ddp.fit()
fsdp = Trainer(tiny_wan_config(out / "fsdp", ds, cache, parallel="fsdp",
                               activation_checkpointing=True, **run), store=store)
fsdp.fit()
local = sum(p.to_local().numel() for p in fsdp.objective.model.transformer.blocks.parameters())
doc = {{"rank": ddp.rank, "world": ddp.world, "first": first, "model": module_hash(ddp.model),
        "block_local": local}}
(out / f"rank{{ddp.rank}}.json").write_text(json.dumps(doc))
dist.destroy_process_group()
"""


def metrics(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def runs(tmp_path_factory, tiny_dataset, train_cache) -> Path:
    out = tmp_path_factory.mktemp("wan_parallel")
    script = out / "wan_parallel.py"
    script.write_text(SCRIPT.format(tests=str(Path(__file__).parent), out=str(out), run=RUN,
                                    dataset=str(tiny_dataset), cache=str(train_cache)))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WAM4D_QUIET": "1"}
    res = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                          "--nproc_per_node=2", str(script)],
                         env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    return out


def test_ddp_first_step_is_the_one_process_step_and_ranks_stay_equal(runs, tmp_path, tiny_dataset,
                                                                       train_cache):
    ranks = [json.loads((runs / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [d["world"] for d in ranks] == [2, 2]
    assert not set(ranks[0]["first"]) & set(ranks[1]["first"])  # each rank its own windows
    assert ranks[0]["model"] == ranks[1]["model"]  # gradients were averaged every step
    ddp = metrics(runs / "ddp")
    assert [m["step"] for m in ddp] == [1, 2, 3]  # rank 0 writes, once per step
    # one process, the same initial weights (seed 0), rank 0's windows and noise, and the
    # latents the two ranks encoded (every episode's files there, none encoded again)
    store = StoreConfig(latents=True, latents_dir=str(runs / "latents"))
    one = Trainer(tiny_wan_config(tmp_path / "one", tiny_dataset, train_cache, **RUN), store=store)
    files = sorted(one.latents.path.glob("episode_*.npy"))
    assert len(files) == len(one.parts.train_eps + one.parts.val_eps)
    assert all(f.stat().st_mtime < (runs / "ddp" / "metrics.jsonl").stat().st_mtime for f in files)
    batch = collate([one.train_set[i] for i in ranks[0]["first"]])
    noise = draw_noise(one.model, 2, noise_seed(0, 0, 0, 0), one.device, one.cfg.time_shift)
    one.objective.train()
    with torch.no_grad():
        losses = one.objective(batch, noise, batch["teacher"])
    for k in KEYS[:5]:
        assert float(losses[k.split("/")[1]]) == pytest.approx(ddp[0][k], rel=1e-6, abs=0), k
    state = ck.load_checkpoint(runs / "ddp")
    one.model.load_state_dict(state["model"])  # the checkpoint holds the ranks' common weights
    assert module_hash(one.model) == ranks[0]["model"]


def test_fsdp_shards_the_wan_blocks_and_follows_ddp(runs):
    ranks = [json.loads((runs / f"rank{r}.json").read_text()) for r in (0, 1)]
    blocks = ck.load_checkpoint(runs / "ddp")["model"]
    total = sum(v.numel() for k, v in blocks.items() if k.startswith("transformer.blocks."))
    assert sum(d["block_local"] for d in ranks) == total  # every block parameter on one rank
    assert all(d["block_local"] < 0.6 * total for d in ranks)
    ddp, fsdp = metrics(runs / "ddp"), metrics(runs / "fsdp")
    assert all(fsdp[0][k] == ddp[0][k] for k in KEYS[:5])  # same weights, batch and noise
    for a, b in zip(ddp, fsdp, strict=True):
        for k in KEYS:
            assert b[k] == pytest.approx(a[k], rel=1e-5), (a["step"], k)
    a, b = ck.load_checkpoint(runs / "ddp"), ck.load_checkpoint(runs / "fsdp")
    assert a["model"].keys() == b["model"].keys()
    for k, v in a["model"].items():
        torch.testing.assert_close(b["model"][k], v, rtol=1e-4, atol=1e-5)
