"""pipeline.yaml parsing: typed sections, loud errors, overrides, CLI help."""

import subprocess
import sys
from pathlib import Path

import pytest

from wam4d.cli.commands import main, split_overrides
from wam4d.config import ConfigError, PipelineConfig, load_pipeline
from wam4d.extract import TEACHERS
from wam4d.registry import UnknownNameError

ROOT = Path(__file__).resolve().parents[1]


def test_repository_pipeline_yaml_is_the_default():
    assert load_pipeline(ROOT / "pipeline.yaml") == PipelineConfig()


def test_sections_are_frozen():
    cfg = load_pipeline(None)
    with pytest.raises(AttributeError):
        cfg.train.steps = 3  # type: ignore[misc]


def test_unknown_key_lists_valid_keys(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("collect:\n  episodes: 3\n")
    with pytest.raises(ConfigError) as err:
        load_pipeline(path)
    msg = str(err.value)
    assert "collect: unknown key(s) episodes" in msg and "episodes_per_task" in msg


def test_unknown_section(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("trian:\n  steps: 3\n")
    with pytest.raises(ConfigError, match="unknown key.*trian.*valid keys are: bench, collect"):
        load_pipeline(path)


@pytest.mark.parametrize("override, message", [
    ("--train.steps=abc", "train.steps: expected an integer, got 'abc'"),
    ("--train.steps=0", "train.steps: 0 is below the minimum 1"),
    ("--train.mode=fancy", "train.mode: 'fancy' is not one of"),
    ("--collect.sidecar=3", "collect.sidecar: expected true or false"),
    ("--train.align.tau_sim=-1", "train.align.tau_sim: -1.0 is below the minimum"),
    ("--train.betas=[0.9]", "train.betas: expected 2 values"),
])
def test_bad_values_name_the_field(override, message):
    with pytest.raises(ConfigError) as err:
        load_pipeline(None, [override])
    assert message in str(err.value)


@pytest.mark.parametrize("override", ["--train.lr=.inf", "--train.lr=.nan", "--train.align.tau_sim=-.inf",
                                      "--train.betas=[0.9, .inf]"])
def test_non_finite_numbers_are_refused(override):
    with pytest.raises(ConfigError, match="expected a finite number"):
        load_pipeline(None, [override])


@pytest.mark.parametrize("text, message", [
    ("train:\n  steps: 3\n  lr: [1, 2\ncollect: {}\n", "line 4, column 8: invalid YAML"),
    ("train:\n  steps: 3\n  log_every: 1\n  steps: 4\n",
     "line 4, column 3: invalid YAML: key 'steps' given twice (first on line 2)"),
    ("collect: {seed: 1, seed: 2}\n", "line 1, column 20: invalid YAML: key 'seed' given twice"),
])
def test_malformed_file_names_the_file_and_line(tmp_path, text, message):
    path = tmp_path / "pipeline.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_pipeline(path)
    assert str(err.value).startswith(f"{path}, {message}"), str(err.value)


def test_a_plain_value_for_a_section_is_an_error_in_the_file(tmp_path):
    path = tmp_path / "pipeline.yaml"
    path.write_text("train: 5\n")
    with pytest.raises(ConfigError) as err:
        load_pipeline(path, ["--train.steps=3"])
    assert str(err.value) == f"{path}: train: expected a section (a mapping of keys to values), got 5"
    path.write_text("train:\n  align: [1]\n")
    with pytest.raises(ConfigError, match="pipeline.yaml: train: align: expected a section"):
        load_pipeline(path, ["--train.align.layer=1"])


def test_dotted_overrides_nested():
    cfg = load_pipeline(None, ["--collect.episodes_per_task=5", "--train.align.layer=2",
                               "--collect.tasks=[reach-v3]"])
    assert cfg.collect.episodes_per_task == 5
    assert cfg.train.align.layer == 2
    assert cfg.collect.tasks == ("reach-v3",)


def test_split_overrides():
    plain, over = split_overrides(["collect", "--resume", "--collect.seed=3", "--config", "x"])
    assert plain == ["collect", "--resume", "--config", "x"] and over == ["--collect.seed=3"]


def test_cli_reports_config_errors(capsys):
    assert main(["collect", "--collect.horizon=-4"]) == 2
    assert "collect.horizon: -4 is below the minimum 1" in capsys.readouterr().err


def test_registry_unknown_name_lists_available():
    with pytest.raises(UnknownNameError) as err:
        TEACHERS.get("tracee")
    assert "unknown teacher 'tracee'" in str(err.value) and "geometric" in str(err.value)


@pytest.mark.parametrize("cmd", [[], ["collect"], ["extract"], ["train"], ["eval"], ["cache"],
                                 ["bench"], ["run"], ["compare"]])
def test_help_fits_a_terminal(cmd):
    res = subprocess.run([sys.executable, "-m", "wam4d.cli", *cmd, "--help"],
                         capture_output=True, text=True, timeout=60,
                         env={**__import__("os").environ, "COLUMNS": "80"})
    assert res.returncode == 0, res.stderr
    assert "usage: wam4d" in res.stdout
    assert max(len(line) for line in res.stdout.splitlines()) <= 100


def test_repository_pipeline_yaml_is_the_generated_one():
    """pipeline.yaml lists every field (commented out) as scripts/gen_pipeline_yaml.py writes it."""
    import runpy

    render = runpy.run_path(str(ROOT / "scripts" / "gen_pipeline_yaml.py"))["render"]
    assert (ROOT / "pipeline.yaml").read_text() == render(), "run scripts/gen_pipeline_yaml.py"


@pytest.mark.parametrize("bad", ["", ".", "..", "../../escaped", "a/b", "a\\b", "/abs", "a\0b", " .. "])
def test_a_name_used_as_a_folder_must_be_one_plain_name(bad):
    from wam4d.configtools import path_component

    with pytest.raises(ConfigError, match=r"^eval\.name: .* names a folder, but .*not a path$"):
        path_component(bad, "eval.name")
    for good in ("baseline-s1", "4d-wam", "v1.2", "..x"):
        assert path_component(good, "eval.name") == good


def test_eval_name_cannot_escape_eval_output(tmp_path, capsys):
    """Drill 10: --eval.name=../../escaped wrote results two folders above eval.output."""
    out = tmp_path / "a" / "b" / "eval"
    code = main(["eval", "rollouts", "--eval.policy=expert", "--eval.tasks=[reach-v3]", f"--eval.output={out}",
                 "--eval.name=../../escaped", "--eval.episodes_per_task=1", "--eval.horizon=8",
                 "--eval.perturbations=[]", "--eval.workers=1", "--eval.videos_per_condition=0"])
    err = capsys.readouterr().err
    assert code == 2 and "eval.name: '../../escaped' names a folder, but it holds a path separator" in err
    assert list(tmp_path.rglob("*")) == []  # nothing written, inside eval.output or above it


def test_integers_have_an_upper_bound(capsys):
    """Drill 12: train.steps=2**70 was accepted."""
    assert main(["train", f"--train.steps={2**70}"]) == 2
    err = capsys.readouterr().err
    assert f"train.steps: {2**70} is out of range; wam4d's integers lie within" in err
    with pytest.raises(ConfigError, match=r"eval\.seed: -?\d+ is out of range"):
        load_pipeline(None, [f"eval.seed={2**31}"])
    assert load_pipeline(None, [f"train.seed={2**31 - 1}"]).train.seed == 2**31 - 1


def test_a_config_that_is_not_a_text_file_is_named(tmp_path, monkeypatch, capsys):
    """Drill 12: --config given a directory or a binary file, or ./pipeline.yaml a directory,
    gave a raw IsADirectoryError / UnicodeDecodeError."""
    folder = tmp_path / "configs"
    folder.mkdir()
    binary = tmp_path / "model.yaml"
    binary.write_bytes(bytes(range(128, 256)) * 4)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "pipeline.yaml").mkdir()
    for argv, says in [(["--config", str(folder)], f"{folder}: is a directory, not a config file"),
                       (["--config", str(binary)], f"{binary}: is not a text (UTF-8) YAML file"),
                       ([], "pipeline.yaml: is a directory, not a config file")]:
        for command in (["train"], ["eval", "rollouts"], ["run"]):
            assert main([*command, *argv]) == 2
            err = capsys.readouterr().err
            assert says in err and "give --config a pipeline.yaml file" in err, err


def test_train_steps_has_a_sane_maximum():
    with pytest.raises(ConfigError, match=r"train\.steps: 1000000000 is above the maximum 100000000"):
        load_pipeline(None, ["train.steps=1000000000"])
