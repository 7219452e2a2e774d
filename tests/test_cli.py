"""The command line itself: no abbreviations, --version, override syntax, help texts."""

import argparse
import importlib.metadata
import os
import subprocess
import sys
from pathlib import Path

import pytest

import wam4d
from wam4d.cli.commands import build_parser, main, split_overrides
from wam4d.config import ConfigError, load_pipeline

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "wam4d.cli", *args], capture_output=True,
                          text=True, timeout=60, cwd=ROOT, env={**os.environ, "COLUMNS": "100"})


@pytest.mark.parametrize("argv, bad, meant", [
    (["collect", "--resum"], "--resum", "--resume"),
    (["train", "--overwr"], "--overwr", "--overwrite"),
    (["extract", "viz", "--epi", "2"], "--epi", "--episode"),
    (["compare", "x.yaml", "--dry"], "--dry", "--dry-run"),
    (["--vers"], "--vers", "--version"),
])
def test_abbreviated_option_is_refused_and_names_the_option(argv, bad, meant, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"unrecognized option {bad}:" in err
    assert f"did you mean {meant}?" in err


def test_every_parser_refuses_abbreviations():
    stack = [build_parser()]
    seen = 0
    while stack:
        parser = stack.pop()
        assert parser.allow_abbrev is False, parser.prog
        seen += 1
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                stack.extend(action.choices.values())
    assert seen >= 12  # wam4d, 8 commands, extract viz, cache info / verify


def test_version_names_the_package_version_and_the_commit_without_torch():
    code = ("import sys\nfrom wam4d.cli import main\ntry:\n    main(['--version'])\n"
            "except SystemExit as e:\n    assert e.code == 0, e.code\n"
            "print('torch' in sys.modules, 'lerobot' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    version, imported = res.stdout.splitlines()
    assert imported == "False False"
    assert version.startswith(f"wam4d {wam4d.__version__} (git ")
    assert wam4d.__version__ == importlib.metadata.version("wam4d")
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                          cwd=ROOT, check=True).stdout.strip()
    assert head in version


@pytest.mark.parametrize("key, value, expected", [
    ("train.lr", "3e-4", 3e-4),
    ("train.seed", "-3", -3),
    ("train.align.layer", "2", 2),
    ("collect.tasks", "[push-v3, reach-v3]", ("push-v3", "reach-v3")),
])
def test_key_space_value_equals_key_equals_value(key, value, expected):
    plain, over = split_overrides(["train", "--resume", f"--{key}", value, "--sweep", "a.b=1,2"])
    assert plain == ["train", "--resume", "--sweep", "a.b=1,2"]
    assert over == [f"--{key}={value}"]
    spaced, joined = load_pipeline(None, over), load_pipeline(None, [f"--{key}={value}"])
    assert spaced == joined != load_pipeline(None)
    section, *rest = key.split(".")
    node = getattr(spaced, section)
    for name in rest:
        node = getattr(node, name)
    assert node == expected


def test_negative_numbers_are_values_not_options():
    _, over = split_overrides(["--train.align.layer", "-1", "--train.lr", "-2.5e-4"])
    assert over == ["--train.align.layer=-1", "--train.lr=-2.5e-4"]
    with pytest.raises(ConfigError, match="train.lr: -0.00025 is below the minimum 0"):
        load_pipeline(None, over)


def test_exponent_without_a_dot_is_a_number(tmp_path):
    path = tmp_path / "pipeline.yaml"
    path.write_text("train:\n  lr: 2e-4\n")
    assert load_pipeline(path).train.lr == 2e-4
    assert load_pipeline(None, ["--train.lr=5E-4"]).train.lr == 5e-4


@pytest.mark.parametrize("argv", [["--train.lr"], ["--train.lr", "--resume"],
                                  ["--eval.name", "-x"]])
def test_override_without_a_value_says_to_use_equals(argv):
    with pytest.raises(ConfigError, match=rf"override {argv[0]} has no value.*{argv[0]}=VALUE"):
        split_overrides(["train", *argv])


def test_override_without_a_value_is_a_usage_error(capsys):
    assert main(["train", "--train.lr"]) == 2
    assert "write --train.lr=VALUE" in capsys.readouterr().err


def test_compare_help_has_a_description_and_examples():
    res = _cli("compare", "--help")
    assert res.returncode == 0, res.stderr
    assert "Train and evaluate the arms of an experiment; one report." in res.stdout
    assert "examples:\n  wam4d compare experiments/" in res.stdout


@pytest.mark.parametrize("cmd, text", [
    (["extract", "viz"], "dataset episode index to draw"),
    (["eval"], "print the perturbation dimensions"),
    (["cache", "info"], "the feature cache folder"),
    (["cache", "verify"], "the feature cache folder"),
    (["bench"], "cost: time and peak memory of a training step"),
])
def test_options_and_arguments_have_help(cmd, text):
    res = _cli(*cmd, "--help")
    assert res.returncode == 0, res.stderr
    assert text in " ".join(res.stdout.split())
