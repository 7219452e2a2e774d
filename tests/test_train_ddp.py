"""DDP under torchrun: 2 CPU processes (gloo) see disjoint data and stay in sync."""

import json
import os
import subprocess
import sys
from pathlib import Path

from wam4d.models import checkpoint as ck
from wam4d.train.align import module_hash

SCRIPT = """
import json, sys
from pathlib import Path
sys.path.insert(0, {tests!r})
import torch.distributed as dist
from fixtures_train import tiny_train_config
from wam4d.train.align import module_hash
from wam4d.train.trainer import Trainer

out = Path({out!r})
trainer = Trainer(tiny_train_config(out / "run", {dataset!r}, {cache!r}, steps=3, batch_size=2,
                                    log_every=1, ckpt_every=3))
first = next(iter(trainer.sampler))
trainer.fit()
doc = {{"rank": trainer.rank, "world": trainer.world, "first": first,
        "model": module_hash(trainer.model), "p_h": module_hash(trainer.objective.aligner.p_h)}}
(out / f"rank{{trainer.rank}}.json").write_text(json.dumps(doc))
dist.destroy_process_group()
"""


def test_torchrun_two_cpu_processes(tmp_path, tiny_dataset, train_cache):
    script = tmp_path / "ddp_train.py"
    script.write_text(SCRIPT.format(tests=str(Path(__file__).parent), out=str(tmp_path),
                                    dataset=str(tiny_dataset), cache=str(train_cache)))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WAM4D_QUIET": "1"}
    torchrun = Path(sys.executable).with_name("torchrun")
    res = subprocess.run([str(torchrun), "--standalone", "--nproc_per_node=2", str(script)],
                         env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [d["world"] for d in ranks] == [2, 2]
    assert not set(ranks[0]["first"]) & set(ranks[1]["first"])  # each rank its own windows
    assert ranks[0]["model"] == ranks[1]["model"]  # gradients were averaged every step
    assert ranks[0]["p_h"] == ranks[1]["p_h"]
    state = ck.load_checkpoint(tmp_path / "run")  # written by rank 0 only
    assert state["step"] == 3
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == [1, 2, 3]  # one writer, no duplicates
    from wam4d.models import BACKBONES

    model = BACKBONES.get("wam_dit")("default", **state["meta"]["model_config"])
    model.load_state_dict(state["model"])
    assert module_hash(model) == ranks[0]["model"]
