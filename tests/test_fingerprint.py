"""Result identity declared once on the config fields, read by every resume check and fingerprint;
profiles touch only what neither the file nor the command line gave."""

from __future__ import annotations

import dataclasses

from wam4d.cli.run import QUICK_TASKS, resolve
from wam4d.cli.run import fingerprint as run_fingerprint
from wam4d.config import EvalConfig, PipelineConfig, TrainConfig, given_keys, load_pipeline
from wam4d.fingerprint import (
    digest,
    identity,
    result_fields,
    resumable_fields,
    resume_checked,
    section_identity,
)
from wam4d.train.resume import RESUMABLE


def test_train_declarations_drive_resume_and_fingerprints():
    assert RESUMABLE == resumable_fields(TrainConfig)
    assert {"steps", "num_workers", "output", "device"} <= RESUMABLE and "lr" not in RESUMABLE
    base = TrainConfig()
    # a field that defines the result changes every fingerprint; one that does not changes none
    for kind in ("train",):
        same = section_identity(kind, dataclasses.replace(base, num_workers=7, output="elsewhere"))
        assert same == section_identity(kind, base)
        assert section_identity(kind, dataclasses.replace(base, lr=5e-4)) != section_identity(kind, base)
    assert run_fingerprint(dataclasses.replace(base, log_every=3), "") == run_fingerprint(base, "")
    assert run_fingerprint(dataclasses.replace(base, seed=3), "") != run_fingerprint(base, "")


def test_eval_fields_define_only_their_analyses():
    assert "probe_lr" in result_fields(EvalConfig, "probe")
    assert "probe_lr" not in result_fields(EvalConfig, "suite")
    assert "horizon" in result_fields(EvalConfig, "suite") and "horizon" not in result_fields(EvalConfig, "probe")
    # resuming: inputs and result fields are checked, growing counts are not
    suite = resume_checked(EvalConfig, "suite")
    assert {"checkpoint", "dataset", "seed", "horizon", "level"} <= set(suite)
    assert "episodes_per_task" not in suite and "videopred_samples" not in suite
    assert {"videopred_samples", "videopred_flow_steps"} <= set(resume_checked(EvalConfig, "videopred"))
    a, b = EvalConfig(), dataclasses.replace(EvalConfig(), probe_steps=5)
    assert identity(a, "suite") == identity(b, "suite") and identity(a, "probe") != identity(b, "probe")


def test_digest_is_canonical():
    assert digest({"a": 1, "b": [1, 2]}) == digest({"b": [1, 2], "a": 1})
    assert len(digest({}, length=20)) == 20 and digest({"x": 1}) != digest({"x": 2})
    assert digest({"a": 1}, compact=True) != digest({"a": 1})  # a different canonical text


def test_profile_leaves_explicit_values_even_when_they_equal_the_default(tmp_path):
    spec = tmp_path / "pipeline.yaml"
    spec.write_text("train:\n  steps: 2000\nrun:\n  profile: quick\n")
    overrides = ["--eval.episodes_per_task=20"]
    cfg = load_pipeline(spec, overrides)
    given = given_keys(spec, overrides)
    assert {"train.steps", "eval.episodes_per_task", "run.profile"} <= given
    assert cfg.train.steps == TrainConfig().steps == 2000  # the default, given explicitly
    resolved = resolve(cfg, given)
    assert resolved.train.steps == 2000 and resolved.eval.episodes_per_task == 20
    assert resolved.train.batch_size == 32 and resolved.collect.episodes_per_task == 20  # profile
    untouched = resolve(PipelineConfig())
    assert untouched.train.steps == 1200  # nothing given: the profile's size
    assert untouched.collect.tasks == QUICK_TASKS and "reach-v3" not in untouched.collect.tasks
    assert (untouched.train.patch, untouched.train.action_norm) == (16, "minmax")  # the recipe's
    assert resolve(load_pipeline(spec, ["--collect.tasks=[reach-v3]"]),
                   given_keys(spec, ["--collect.tasks=[reach-v3]"])).collect.tasks == ("reach-v3",)


def test_run_says_when_it_replaces_a_given_value(tmp_path, caplog):
    spec = tmp_path / "pipeline.yaml"
    spec.write_text("train:\n  mode: online\n")
    cfg = load_pipeline(spec)
    with caplog.at_level("WARNING"):
        resolved = resolve(cfg, given_keys(spec))
    assert resolved.train.mode == "cached"
    assert "train.mode = cached (was online)" in caplog.text


def test_the_shipped_pipeline_yaml_gives_nothing_so_profiles_apply():
    from pathlib import Path

    spec = Path(__file__).resolve().parents[1] / "pipeline.yaml"
    assert given_keys(spec) == frozenset()
    assert resolve(load_pipeline(spec), given_keys(spec)).train.steps == 1200  # the quick profile


def test_a_field_added_with_the_old_behaviour_as_default_keeps_fingerprints():
    from wam4d.config import ExtractConfig

    base = ExtractConfig()
    assert "clip_policy" not in identity(base)  # the default: what earlier caches did
    other = dataclasses.replace(base, clip_policy="whole_segment")
    assert identity(other)["clip_policy"] == "whole_segment"
    assert section_identity("extract", other) != section_identity("extract", base)
    assert "clip_policy" in result_fields(ExtractConfig)  # it still defines the result


# Fingerprints of the default sections. A change here changes the fingerprint of every recorded
# run (`wam4d compare` would redo them, kept results would not be adopted): a field added with
# the old behaviour as its default is declared result="unless-default"; any other change must say
# in experiments/README.md which recorded runs it re-runs, and update the value here.
DEFAULT_IDENTITIES = {
    "collect": "55788fb0fd9334f7", "store": "6df67ac14ccb6f5c", "extract": "50dc0dbffd856b51",
    "train": "6958632abe43df6f", "suite": "f8b8ca267fd916e1", "videopred": "413aee5ced97d025",
    "probe": "8f5210e009f1b032", "similarity": "c4cc379a521315d8",
}


def test_default_fingerprints_are_the_recorded_ones():
    from wam4d.config import CollectConfig, ExtractConfig, StoreConfig

    sections = {"collect": CollectConfig(), "store": StoreConfig(), "extract": ExtractConfig(),
                "train": TrainConfig(), **{k: EvalConfig() for k in ("suite", "videopred", "probe", "similarity")}}
    now = {kind: digest(section_identity(kind, s)) for kind, s in sections.items()}
    assert now == DEFAULT_IDENTITIES


def test_a_checkpoint_recorded_before_an_unless_default_field_resumes_as_its_default():
    from wam4d.configtools import to_dict
    from wam4d.train.resume import recorded_config

    now = to_dict(TrainConfig())
    old = {k: v for k, v in now.items() if k not in ("action_norm", "state_dims", "action_time")}
    filled = recorded_config(old)
    assert [k for k in now if k not in RESUMABLE and filled.get(k) != now[k]] == []
    changed = recorded_config({**old, "action_norm": "minmax"})
    assert changed["action_norm"] == "minmax"  # a recorded value is kept, not overwritten
