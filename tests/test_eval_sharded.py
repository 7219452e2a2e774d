"""Sharded evaluation (eval/shards.py): 2 torchrun ranks give the records and tables of 1 rank;
a partial sharded run resumes with another world size, no episode lost or doubled; shards
that ran another config are refused."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from wam4d.config import EvalConfig
from wam4d.errors import Wam4dError
from wam4d.eval.analyses import rollouts
from wam4d.eval.runner import prepare
from wam4d.eval.shards import SHARDS, ShardDone

TIMINGS = ("seconds", "policy_seconds", "video")
REPO = Path(__file__).resolve().parents[1]


def base_cfg(checkpoint: Path, out: Path, **kw) -> EvalConfig:
    base = dict(checkpoint=str(checkpoint), episodes_per_task=3, horizon=12, flow_steps=2, workers=1,
                videos_per_condition=1, perturbations=("noise",), output=str(out))
    return EvalConfig(**{**base, **kw})


def run_folder(out: Path) -> Path:
    (model,) = [p for p in (out / "rollouts").iterdir() if p.is_dir()]
    return model


def records(out: Path) -> tuple[dict, int]:
    """Episode records keyed by (condition, task, episode) without timings and video paths, and
    the number of lines read (a key twice would show)."""
    recs, lines = {}, 0
    for path in sorted(run_folder(out).glob("*/episodes.jsonl")):
        for line in path.read_text().splitlines():
            r = json.loads(line)
            recs[r["condition"], r["task"], r["episode"]] = {k: v for k, v in r.items() if k not in TIMINGS}
            lines += 1
    return recs, lines


def tables(out: Path) -> dict:
    """summary.json with video paths relative to the run, and the tables as written."""
    run = run_folder(out)
    summary = json.loads((run / "summary.json").read_text())
    for cond in summary["conditions"].values():
        for clip in cond["videos"]:
            assert Path(clip["video"]).is_file()
            clip["video"] = str(Path(clip["video"]).relative_to(run))
    return {"summary": summary, "md": (run / "summary.md").read_text(),
            "table": (out / "rollouts" / "rollouts.md").read_text()}


@pytest.fixture(scope="module")
def one_rank(tmp_path_factory, tiny_checkpoint) -> Path:
    """The reference: the run in one process."""
    out = tmp_path_factory.mktemp("one") / "eval"
    rollouts(prepare(base_cfg(tiny_checkpoint, out)), resume=False, overwrite=False)
    return out


def test_two_torchrun_ranks_give_the_records_of_one(tmp_path, tiny_checkpoint, one_rank):
    out = tmp_path / "eval"
    cfg = base_cfg(tiny_checkpoint, out)
    overrides = [f"--eval.{k}={json.dumps(v) if isinstance(v, tuple) else v}"
                 for k, v in dataclasses.asdict(cfg).items()
                 if k in ("checkpoint", "episodes_per_task", "horizon", "flow_steps", "workers",
                          "videos_per_condition", "output")]
    overrides.append('--eval.perturbations=["noise"]')
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WAM4D_QUIET": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                           "-m", "wam4d.cli", "eval", "rollouts", *overrides], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    one, n_one = records(one_rank)
    two, n_two = records(out)
    assert len(one) == n_one == n_two == 2 * 2 * 3  # conditions x tasks x episodes, each once
    assert two == one
    assert tables(out) == tables(one_rank)
    run = run_folder(out)
    assert not (run / SHARDS).exists()  # folded in and removed
    merged = [json.loads(line) for line in (run / "merged_shards.jsonl").read_text().splitlines()]
    assert sorted(m["rank"] for m in merged) == [0, 1] and {m["world"] for m in merged} == {2}
    assert "world_size: 2" in (run / "eval_config.yaml").read_text()  # provenance, not identity
    assert (run / "run.json").read_text() == (run_folder(one_rank) / "run.json").read_text()


def test_a_partial_sharded_run_resumes_with_another_world_size(tmp_path, tiny_checkpoint, one_rank):
    """Shard 1 of 3 runs (its part of shard 0/2 is deleted as if lost); an unsharded --resume
    folds in what is recorded, runs the rest and equals the one-process run."""
    out = tmp_path / "eval"
    cfg = base_cfg(tiny_checkpoint, out)
    for spec in ("0/2", "1/3"):
        with pytest.raises(ShardDone, match="without eval.shard"):
            rollouts(prepare(dataclasses.replace(cfg, shard=spec)), resume=True, overwrite=False)
    run = run_folder(out)
    shard_recs = lambda r: [line for p in (run / SHARDS / f"rank{r}").glob("*/episodes.jsonl")  # noqa: E731
                            for line in p.read_text().splitlines()]
    assert len(shard_recs(0)) == 6 and len(shard_recs(1)) == 2  # jobs 0, 2, ...; 1, 7 (4, 10 ran)
    (run / SHARDS / "rank0" / "clean" / "episodes.jsonl").unlink()  # a lost part
    with pytest.raises(Wam4dError, match="--resume"):
        rollouts(prepare(cfg), resume=False, overwrite=False)
    rollouts(prepare(cfg), resume=True, overwrite=False)
    two, lines = records(out)
    assert lines == len(two) == 12 and two == records(one_rank)[0]
    assert tables(out) == tables(one_rank)
    assert not (run / SHARDS).exists()


def test_shards_that_ran_another_config_are_refused(tmp_path, tiny_checkpoint):
    out = tmp_path / "eval"
    cfg = base_cfg(tiny_checkpoint, out, episodes_per_task=1, perturbations=())
    with pytest.raises(ShardDone):
        rollouts(prepare(dataclasses.replace(cfg, shard="0/2")), resume=False, overwrite=False)
    other = dataclasses.replace(cfg, horizon=8)
    with pytest.raises(Wam4dError, match="another config: horizon is 12 there and 8 here"):
        rollouts(prepare(dataclasses.replace(other, shard="1/2")), resume=False, overwrite=False)
    with pytest.raises(Wam4dError, match="another config: horizon"):  # nor merged by the owner
        rollouts(prepare(other), resume=True, overwrite=False)
    with pytest.raises(Wam4dError, match="overwrite"):
        rollouts(prepare(dataclasses.replace(cfg, shard="1/2")), resume=True, overwrite=True)
    with pytest.raises(Wam4dError, match="RANK/WORLD"):
        rollouts(prepare(dataclasses.replace(cfg, shard="2")), resume=True, overwrite=False)
