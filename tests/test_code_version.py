"""Each stage's declared code version follows its code (wam4d/code_version.py)."""

import ast
import json
from pathlib import Path

import pytest

from wam4d import code_version as cv

RECORD = Path(__file__).with_name("stage_sources.json")


def test_every_stage_code_matches_the_hash_recorded_for_its_version():
    """Fails when a stage's code changed while its version stayed: decide whether results can
    change (then bump ``CODE_VERSIONS[stage]`` in wam4d/code_version.py), then record with
    ``python scripts/stage_versions.py --record``."""
    recorded = json.loads(RECORD.read_text())
    assert set(recorded) == set(cv.CODE_VERSIONS)
    stale = {s: (recorded[s], cv.source_hash(s)) for s, v in cv.CODE_VERSIONS.items()
             if recorded[s] != {"version": v, "sources": cv.source_hash(s)}}
    assert not stale, (
        f"the code of {', '.join(stale)} changed since its version was recorded ({stale}): if a "
        "change can alter results, bump its number in wam4d/code_version.py; then run "
        "`python scripts/stage_versions.py --record`")


def test_the_hash_ignores_docstrings_and_comments_but_not_code():
    a = "def f(x):\n    \"\"\"Doc.\"\"\"\n    return x + 1  # one\n"
    b = "def f(x):\n    \"\"\"Other words.\"\"\"\n\n    return x + 1\n"
    c = "def f(x):\n    \"\"\"Doc.\"\"\"\n    return x + 2\n"
    dump = [ast.dump(cv._strip_docstrings(ast.parse(s))) for s in (a, b, c)]
    assert dump[0] == dump[1] != dump[2]


def test_a_version_enters_identities_only_once_bumped(monkeypatch):
    assert cv.code_identity("train", "eval") == {}
    monkeypatch.setitem(cv.CODE_VERSIONS, "train", 2)
    assert cv.code_identity("train", "eval") == {"code": {"train": 2}}
    with pytest.raises(KeyError, match="known: collect, extract"):
        cv.version("report")


def test_a_compare_report_says_when_its_steps_come_from_different_code(monkeypatch):
    from types import SimpleNamespace

    from wam4d.compare.plan import step_fingerprint
    from wam4d.compare.report import code_note
    from wam4d.config import TrainConfig

    plan = SimpleNamespace(steps=[SimpleNamespace(key=f"train/a/s{i}", kind="train") for i in range(3)]
                           + [SimpleNamespace(key="suite/a/s0", kind="suite")])
    done = {s.key for s in plan.steps}
    state = {"steps": {"train/a/s0": {}, "train/a/s1": {"code": {"train": 1}},
                       "train/a/s2": {"code": {"train": 2}}, "suite/a/s0": {"code": {"eval": 1}}}}
    note = code_note(plan, state, done)
    assert "Code versions of the finished steps: eval 1, train 1/2." in note
    assert "**Mixed code.** train steps come from versions 1 (2 steps), 2 (1 steps)" in note
    state["steps"]["train/a/s2"]["code"]["train"] = 1
    assert "Mixed" not in code_note(plan, state, done)
    before = step_fingerprint("train", [TrainConfig()], ["x"])
    monkeypatch.setitem(cv.CODE_VERSIONS, "train", 2)
    assert step_fingerprint("train", [TrainConfig()], ["x"]) != before  # old steps are stale now


def test_a_bumped_version_refuses_to_continue_results_of_the_old_code(
        monkeypatch, tmp_path, tiny_dataset, capsys):
    """A resumed extraction, training or evaluation would mix two versions of the code."""
    from fixtures_train import tiny_train_config

    from wam4d.cli.commands import main
    from wam4d.config import EvalConfig
    from wam4d.errors import Wam4dError
    from wam4d.eval.analyses import rollouts
    from wam4d.eval.runner import prepare
    from wam4d.store.cache import FeatureCache
    from wam4d.train.trainer import Trainer, train

    cache = tmp_path / "cache"
    args = ["extract", f"--extract.dataset={tiny_dataset}", f"--extract.output={cache}",
            "--extract.teacher=random", '--extract.teacher_args={"patch": 16, "dim": 16}',
            "--extract.clip_frames=16", "--store.fsync=false"]
    assert main(args) == 0
    run = tmp_path / "run"
    train(tiny_train_config(run, tiny_dataset, steps=2, ckpt_every=2))
    ev = EvalConfig(policy="expert", dataset=str(tiny_dataset), tasks=("reach-v3",), episodes_per_task=1,
                    horizon=20, workers=1, output=str(tmp_path / "eval"), videos_per_condition=0,
                    perturbations=())
    rollouts(prepare(ev), resume=False, overwrite=False)
    for stage in ("extract", "train", "eval"):
        monkeypatch.setitem(cv.CODE_VERSIONS, stage, 2)
    FeatureCache.open(cache).drop_marker(0)
    capsys.readouterr()
    assert main([*args, "--resume"]) == 2
    err = capsys.readouterr().err
    assert """code: cache has '<missing>', expected {"extract": 2}""" in err
    with pytest.raises(Wam4dError, match="trained by train code version 1, this wam4d has version 2"):
        Trainer(tiny_train_config(run, tiny_dataset, steps=4), resume=True)
    with pytest.raises(Wam4dError, match="cannot resume, code changed"):
        rollouts(prepare(ev), resume=True, overwrite=False)
