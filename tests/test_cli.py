"""The command line itself: no abbreviations, --version, override syntax, help texts."""

import argparse
import ast
import importlib.metadata
import json
import os
import re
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


STAGE_HELP = {  # command words -> (sections listed, a few keys as help shows them)
    ("collect",): (("collect",), ["--collect.episodes_per_task INT successful demonstrations kept "
                                  "per task (default: 40, >= 1)"]),
    ("extract",): (("extract", "store"), ["--extract.teacher STR teacher name",
                                          "--store.dtype {float16,bfloat16,float32}"]),
    ("extract", "viz"): (("extract",), ["--extract.clip_frames INT"]),
    ("train",): (("train", "train.align"), ["--train.steps INT optimisation steps (default: 2000, >= 1, <= 100000000)",
                                            "--train.lr FLOAT peak learning rate",
                                            "--train.align.layer INT 0-based block index"]),
    ("eval",): (("eval",), ["--eval.level INT perturbation level (1 mild ... 5 severe) "
                            "(default: 2, >= 1, <= 5)"]),
    ("bench",): (("bench",), ["--bench.modes LIST training modes measured, in table order "
                              "(default: [baseline, cached, online], items from "
                              "baseline|cached|online)"]),
    ("run",): (("run",), ["--run.profile {quick,paper,tiny}", "wam4d STAGE --help"]),
}


def _help(words, capsys) -> str:
    with pytest.raises(SystemExit) as exit_:
        main([*words, "--help"])
    assert exit_.value.code == 0
    return capsys.readouterr().out


def _keys(section: str) -> list[str]:
    """Every dotted key of pipeline section ``section`` (nested sections included)."""
    import dataclasses

    from wam4d.config import PipelineConfig

    def walk(obj, dotted):
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            yield from (walk(value, f"{dotted}.{f.name}") if dataclasses.is_dataclass(value)
                        else [f"{dotted}.{f.name}"])

    return list(walk(getattr(PipelineConfig(), section), section))


@pytest.mark.parametrize("words", list(STAGE_HELP), ids=" ".join)
def test_stage_help_lists_every_key_with_its_default_and_doc_in_100_columns(words, capsys,
                                                                           monkeypatch):
    monkeypatch.setenv("COLUMNS", "240")  # wider than the help may be
    text = _help(words, capsys)
    too_long = [line for line in text.splitlines() if len(line) > 100]
    assert not too_long, too_long
    flat = " ".join(text.split())
    groups, shown = STAGE_HELP[words]
    for group in groups:
        assert f"\n{group} settings:\n" in text
    for section in {g.split(".")[0] for g in groups}:
        for key in _keys(section):
            assert f"--{key} " in flat, key
    for piece in shown:
        assert piece in flat, piece
    assert ("--train.steps INT" in flat) == (words == ("train",))  # only its own sections


def test_every_config_key_has_a_doc():
    import dataclasses
    from typing import get_type_hints

    from wam4d.config import PipelineConfig

    missing = []

    def walk(cls, dotted):
        hints = get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(hints[f.name]):
                walk(hints[f.name], f"{dotted}{f.name}.")
            elif not f.metadata.get("doc"):
                missing.append(dotted + f.name)

    walk(PipelineConfig, "")
    assert not missing


def test_help_of_every_command_imports_neither_torch_nor_lerobot():
    code = ("import contextlib, io, sys\nfrom wam4d.cli.commands import main\n"
            "for words in ([], ['collect'], ['extract'], ['extract', 'viz'], ['cache', 'info'],\n"
            "              ['train'], ['eval'], ['bench'], ['run'], ['compare']):\n"
            "    with contextlib.redirect_stdout(io.StringIO()):\n"
            "        try:\n            main([*words, '--help'])\n"
            "        except SystemExit as e:\n            assert e.code == 0, (words, e.code)\n"
            "print(sorted(m for m in ('torch', 'lerobot', 'zarr', 'scipy', 'av') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"


def _parsers():
    """Every subcommand parser: (parser, the help line its parent lists for it)."""
    stack, out = [build_parser()], []
    while stack:
        parser = stack.pop()
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                helps = {a.dest: a.help for a in action._choices_actions}
                for name, sub in action.choices.items():
                    out.append((sub, helps.get(name)))
                    stack.append(sub)
    return out


def test_every_subcommand_has_a_description_its_own_examples_and_help_for_every_argument():
    parsers = _parsers()
    assert len(parsers) == 12  # 9 commands, extract viz, cache info / verify
    for parser, listed in parsers:
        assert listed and parser.description, parser.prog
        examples = parser.epilog.split("examples:\n", 1)[1].split("\n\n")[0].splitlines()
        assert examples and all(e.startswith(f"  {parser.prog}") for e in examples), parser.prog
        for action in parser._actions:
            assert action.help, (parser.prog, action.dest)


@pytest.mark.parametrize("words, text", [
    (["eval"], "ANALYSIS what to run, one of the analyses above (default: rollouts)"),
    (["eval"], "probe trajectory probes on frozen WAM tokens"),
    (["bench"], "{cost} cost: time and peak memory"),
    (["cache", "verify"], "path the feature cache folder"),
    (["extract", "viz"], "--episode EPISODE dataset episode index to draw"),
    (["compare"], "experiment EXPERIMENT.yaml"),
])
def test_positionals_and_options_are_explained(words, text, capsys):
    assert text in " ".join(_help(words, capsys).split())


def test_every_analysis_is_described():
    from wam4d.analysis import ANALYSES, ANALYSIS_SUMMARIES

    assert sorted(ANALYSIS_SUMMARIES) == ANALYSES.names()


def test_missing_inputs_are_named_before_torch_or_lerobot_is_imported(tmp_path):
    """Each case: a command with one input missing -> its error, with the field and the fix."""
    fake = tmp_path / "dataset"  # what the early check looks at: a dataset root's meta/info.json
    (fake / "meta").mkdir(parents=True)
    (fake / "meta" / "info.json").write_text("{}")
    nope = tmp_path / "nope"
    out = [f"--extract.output={tmp_path / 'c'}", f"--train.output={tmp_path / 't'}",
           f"--eval.output={tmp_path / 'e'}", f"--bench.output={tmp_path / 'b'}"]
    cases = [
        (["extract", f"--extract.dataset={nope}"],
         f"wam4d extract: error: extract.dataset: {nope} does not exist; collect one with "
         f"`wam4d collect` or set --extract.dataset=PATH to the root of a LeRobotDataset v3"),
        (["extract", "viz", f"--extract.dataset={tmp_path}"],
         f"wam4d extract viz: error: extract.dataset: {tmp_path} is not a LeRobot dataset "
         "(no meta/info.json)"),
        (["train", f"--train.dataset={nope}"], f"wam4d train: error: train.dataset: {nope} does not exist"),
        (["train", f"--train.dataset={fake}", f"--train.cache={nope}"],
         f"wam4d train: error: train.cache: {nope} does not exist; train.mode=cached reads its "
         "alignment targets there: build it with `wam4d extract`"),
        (["train", "--train.mode=online", f"--train.dataset={fake}", f"--train.cache={fake}"],
         f"wam4d train: error: train.cache: {fake} is not a feature cache (no zarr.json)"),
        (["eval", "suite", f"--eval.checkpoint={nope}"],
         f"wam4d eval: error: eval.checkpoint: {nope} does not exist; train one with `wam4d train`"),
        (["eval", "--eval.policy=expert", f"--eval.dataset={nope}"],
         f"wam4d eval: error: eval.dataset: {nope} does not exist"),
        (["bench", "cost", f"--bench.train_run={nope}"],
         f"wam4d bench: error: bench.train_run: {nope} does not exist"),
    ]
    code = ("import contextlib, io, json, sys\nfrom wam4d.cli.commands import main\nout = []\n"
            "for argv in json.loads(sys.stdin.read()):\n"
            "    err = io.StringIO()\n"
            "    with contextlib.redirect_stderr(err):\n        rc = main(argv)\n"
            "    out.append([rc, err.getvalue()])\n"
            "print(json.dumps([out, [m for m in ('torch', 'lerobot') if m in sys.modules]]))")
    res = subprocess.run([sys.executable, "-c", code], input=json.dumps([a + out for a, _ in cases]),
                         capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    results, imported = json.loads(res.stdout)
    assert imported == []
    for (argv, want), (rc, err) in zip(cases, results, strict=True):
        assert rc == 2 and err.startswith(want) and err.count("error:") == 1, (argv, err)


def test_the_early_check_asks_only_for_what_the_configuration_reads():
    from wam4d.cli.inputs import inputs_of

    ns = argparse.Namespace(sweep=[])
    fields = lambda cmd, *over: [i.field for i in inputs_of(cmd, load_pipeline(None, list(over)), ns)]  # noqa: E731
    assert fields("train") == ["train.dataset", "train.cache"]
    assert fields("train", "--train.mode=baseline") == ["train.dataset"]
    assert fields("train", "--train.trainer=lerobot") == ["train.dataset"]  # the anchor reads no cache
    assert fields("eval") == ["eval.checkpoint"]
    assert fields("eval", "--eval.policy=expert") == []
    assert fields("eval", "--eval.cache=c", "--eval.dataset=d") == [
        "eval.checkpoint", "eval.dataset", "eval.cache"]
    assert [i.field for i in inputs_of("train", load_pipeline(None), argparse.Namespace(
        sweep=["mode=baseline,cached"]))] == ["train.dataset"]  # the stage checks each run's
    assert fields("run") == fields("collect") == []


def test_listing_options_need_no_inputs(capsys):
    assert main(["eval", "--list-perturbations", "--eval.checkpoint=/nonexistent/x"]) == 0
    assert "camera" in capsys.readouterr().out


USER_ERRORS = ("Wam4dError", "ConfigError", "UnknownNameError", "CacheMismatchError",
               "CorruptCacheError", "SystemExit")
STAGE_PREFIX = re.compile(r"^(wam4d|collect|extract|store|cache|train|eval|bench|compare|run|"
                          r"probe|videopred|similarity|rollouts|suite)\b[\w -]*[:(]|^error\b", re.I)


def test_no_error_message_names_its_stage_or_says_error():
    """The rule of cli/commands.py: the CLI's prefix names the command; a message starts with
    what is at fault."""
    from test_layers import modules

    found = []
    for name, path in modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if not (isinstance(node, ast.Call) and node.args):
                continue
            func = node.func.id if isinstance(node.func, ast.Name) else getattr(node.func, "attr", "")
            if func not in USER_ERRORS:
                continue
            first = node.args[0]
            if isinstance(first, ast.JoinedStr):
                first = first.values[0]
            if isinstance(first, ast.Constant) and isinstance(first.value, str) \
                    and STAGE_PREFIX.match(first.value):
                found.append(f"{name}:{node.lineno}: {first.value[:60]!r}")
    assert not found, found


def test_usage_errors_and_stage_errors_have_one_prefix(capsys):
    assert main(["extract", "viz", "--train.lr"]) == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith("wam4d extract viz: error: override --train.lr has no value")
    assert main(["cache", "info", "x", "--train.lr=1"]) == 2
    assert capsys.readouterr().err.startswith(
        "wam4d cache info: error: --train.lr=1: this command reads no pipeline.yaml")
    with pytest.raises(SystemExit):
        main(["run", "--from", "nothing"])
    assert "wam4d run: error: argument --from: invalid choice" in capsys.readouterr().err


@pytest.mark.parametrize("argv, hint", [
    (["compare", "experiments/metaworld_cpu.yaml"], "re-run the same command to continue"),
    (["collect"], "re-run with --resume to continue"),
])
def test_an_interrupt_names_how_that_command_continues(argv, hint, monkeypatch, capsys):
    """compare resumes by itself and has no --resume; collect needs the flag."""
    def interrupted(*_args):
        raise KeyboardInterrupt
    monkeypatch.setattr("wam4d.cli.commands._handler", lambda target: interrupted)
    monkeypatch.setattr("wam4d.cli.commands.check_inputs", lambda *a: None)
    assert main(argv) == 130
    assert f"interrupted; {hint}" in capsys.readouterr().err
