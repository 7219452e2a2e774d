"""The ``wam4d`` command line.

Every subcommand reads ``pipeline.yaml`` (``--config``), applies dotted
overrides (``--train.steps=100`` or ``--train.steps 100``) and hands its stage
only its own section. Handlers are imported lazily so that ``--help`` and
``--version`` are instant. Options are never abbreviated: ``--resum`` is an
error naming ``--resume``, not a silent ``--resume``. The input paths a command
reads are checked before its stage is imported (:mod:`wam4d.cli.inputs`).

Errors have one form. Every error the command prints is one block on stderr,
``wam4d <command>: error: <message>``, with exit status 2: argparse's usage
errors have that form, and :func:`main` prints a configuration or stage error
(``ConfigError``, ``UnknownNameError``, ``Wam4dError``) the same way,
``<command>`` being the subcommand as typed (``wam4d extract viz``). A message
raised anywhere in wam4d therefore neither names its stage nor says "error": it
starts with what is at fault -- a path (``runs/default/cache: ...``), a
configuration key (``train.cache: ...``), an episode -- and ends with the fix
(``tests/test_cli.py`` holds the rule for every raise in the package).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from wam4d.analysis import ANALYSES, ANALYSIS_SUMMARIES
from wam4d.cli.inputs import check_inputs, with_extract_weights
from wam4d.cli.keyhelp import HelpFormatter, add_key_groups
from wam4d.config import ConfigError, PipelineConfig, given_keys, load_pipeline
from wam4d.errors import Wam4dError
from wam4d.eval.shards import ShardDone
from wam4d.registry import UnknownNameError

EPILOG = (
    "Any pipeline.yaml value can be overridden: --SECTION.KEY=VALUE or --SECTION.KEY VALUE\n"
    "  e.g. --collect.episodes_per_task=5 --train.align.layer -1\n"
    "  (a value starting with '-' that is not a number needs '=': --eval.name=-x)"
)

LISTING_FLAGS = ("list_tasks", "list_teachers", "list_perturbations")  # print and exit: no inputs
TOP_EPILOG = (
    "examples:\n"
    "  wam4d run                        # the whole pipeline, stage by stage\n"
    "  wam4d train --help               # a command's options and pipeline.yaml keys\n"
    "  wam4d eval --list-perturbations\n\n" + EPILOG)
RUN_NOTE = (
    "wam4d run reads every section: the keys of collect, store, extract, train, eval and bench\n"
    "are listed by `wam4d STAGE --help` and set the same way here (--train.steps=100); a key\n"
    "neither pipeline.yaml nor the command line sets takes the size of run.profile.")


class Parser(argparse.ArgumentParser):
    """An argument parser that never abbreviates options and names the one meant.

    Subparsers are made of this class too (argparse uses the parent's class).
    """

    def __init__(self, *args: Any, sections: tuple[str, ...] = (), key_note: str = "",
                 **kwargs: Any) -> None:
        kwargs["allow_abbrev"] = False
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)
        self.sections = sections  # pipeline sections whose keys --help lists
        self.key_note = key_note

    def format_help(self) -> str:
        """argparse's help with the keys of :attr:`sections` between the options and the epilog."""
        formatter = self._get_formatter()
        formatter.add_usage(self.usage, self._actions, self._mutually_exclusive_groups)
        formatter.add_text(self.description)
        for group in self._action_groups:
            formatter.start_section(group.title)
            formatter.add_text(group.description)
            formatter.add_arguments(group._group_actions)
            formatter.end_section()
        add_key_groups(formatter, self.sections)
        formatter.add_text(self.key_note)
        formatter.add_text(self.epilog)
        return formatter.format_help()

    def parse_known_args(self, args: Sequence[str] | None = None,  # type: ignore[override]
                         namespace: argparse.Namespace | None = None,
                         ) -> tuple[argparse.Namespace, list[str]]:
        ns, extras = super().parse_known_args(args, namespace)
        for arg in extras:
            name = arg.split("=", 1)[0]
            if not name.startswith("--") or len(name) < 3:
                continue
            meant = sorted(o for o in self._option_string_actions if o.startswith(name))
            if meant:
                self.error(f"unrecognized option {name}: options are not abbreviated; "
                           f"did you mean {' or '.join(meant)}?")
        return ns, extras


class VersionAction(argparse.Action):
    """``--version``: the package version and the git commit it runs from."""

    def __init__(self, option_strings: list[str], dest: str = argparse.SUPPRESS,
                 default: Any = argparse.SUPPRESS, help: str | None = None) -> None:
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        print(version_text())
        parser.exit()


def version_text() -> str:
    """``wam4d 0.1.0 (git <commit>)``; says so when not run from a git checkout."""
    import wam4d
    from wam4d.provenance import git_commit

    commit = git_commit()
    where = (f"git {commit}" if commit != "unknown" else
             "git commit unknown: not running from a git checkout")
    return f"wam4d {wam4d.__version__} ({where}; {Path(wam4d.__file__).resolve().parent})"


def default_config_path() -> Path | None:
    """./pipeline.yaml when present, else None (the built-in defaults)."""
    here = Path.cwd() / "pipeline.yaml"
    return here if here.exists() else None


def _handler(target: str) -> Callable[..., int]:
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def _add_common(p: argparse.ArgumentParser, *, resumable: bool = False) -> None:
    p.add_argument("--config", type=Path, default=None,
                   help="pipeline.yaml to read (default: ./pipeline.yaml, else built-in defaults)")
    if resumable:
        g = p.add_mutually_exclusive_group()
        g.add_argument("--resume", action="store_true", help="continue an existing output")
        g.add_argument("--overwrite", action="store_true", help="delete an existing output first")


def _command(sub: Any, name: str, summary: str, examples: Sequence[str], *,
             sections: tuple[str, ...] = (), key_note: str = "",
             details: str = "") -> argparse.ArgumentParser:
    """A subcommand whose ``--help`` starts with ``summary`` (and ``details``), lists the keys of
    its pipeline ``sections`` and ends with ``examples`` (and how to override a key)."""
    epilog = "examples:\n" + "\n".join(f"  {e}" for e in examples)
    description = summary[0].upper() + summary[1:] + "." + (f"\n\n{details}" if details else "")
    p = sub.add_parser(name, help=summary, description=description,
                       epilog=epilog + ("\n\n" + EPILOG if sections else ""),
                       sections=sections, key_note=key_note)
    p.set_defaults(prog=p.prog)  # errors name the subcommand as typed
    return p


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="wam4d", epilog=TOP_EPILOG,
        description="4D-WAM pipeline: collect demos, extract teacher features into a cache,\n"
                    "train world action models, evaluate and benchmark them.")
    parser.add_argument("--version", action=VersionAction,
                        help="print the version and the git commit, then exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND",
                                help="one of (`wam4d COMMAND --help` for its options):")

    p = _command(sub, "collect", "record scripted Meta-World or LIBERO demos as a LeRobotDataset", [
        "wam4d collect --list-tasks",
        "wam4d collect --collect.tasks=[reach-v3] --collect.episodes_per_task=5",
        "wam4d collect --collect.benchmark=libero --list-tasks   # tasks SUITE/ID (collect/README.md)",
        "wam4d collect --resume          # finish an interrupted collection"],
        sections=("collect",))
    _add_common(p, resumable=True)
    p.add_argument("--list-tasks", action="store_true", help="print the available tasks and exit")
    p.set_defaults(target="wam4d.collect.job:cli_collect", section="collect")

    p = _command(sub, "extract", "run a frozen teacher over a dataset into a feature cache", [
        "wam4d extract --list-teachers",
        "wam4d extract --extract.teacher=geometric --extract.output=runs/a/cache",
        "wam4d extract --resume          # write the missing and failed episodes",
        "wam4d extract viz --episode 3   # look at one episode's tracks"],
        sections=("extract", "store"))
    _add_common(p, resumable=True)
    p.add_argument("--list-teachers", action="store_true", help="print the teachers and exit")
    esub = p.add_subparsers(dest="action", metavar="ACTION",
                            help="leave it out to extract; or one of:")
    v = _command(esub, "viz", "draw one episode's tracks (PNG) and export them (.ply)", [
        "wam4d extract viz --episode 0",
        "wam4d extract viz --episode 2 --out /tmp/viz --extract.teacher=oracle"],
        sections=("extract",))
    _add_common(v)
    v.add_argument("--episode", type=int, default=0,
                   help="dataset episode index to draw (default: 0); its first clip is drawn "
                        "for every camera")
    v.add_argument("--out", type=Path, default=None,
                   help="output directory (default: <extract.output>_viz/episode_NNNNNN)")
    v.set_defaults(target="wam4d.extract.viz:cli_viz")
    p.set_defaults(target="wam4d.extract.job:cli_extract", section=("extract", "store"))

    p = _command(sub, "cache", "inspect or verify a feature cache", [
        "wam4d cache info runs/default/cache",
        "wam4d cache verify runs/default/cache --drop-corrupt"])
    csub = p.add_subparsers(dest="action", metavar="ACTION", required=True, help="one of:")
    for name, text, examples in (
            ("info", "print a cache's provenance, layout and completeness",
             ["wam4d cache info runs/default/cache"]),
            ("verify", "re-read every episode of a cache; non-zero exit on any problem",
             ["wam4d cache verify runs/default/cache",
              "wam4d cache verify runs/default/cache --drop-corrupt   # then: wam4d extract --resume"])):
        c = _command(csub, name, text, examples)
        c.add_argument("path", type=Path,
                       help="the feature cache folder (extract.output of `wam4d extract`)")
        if name == "verify":
            c.add_argument("--drop-corrupt", action="store_true",
                           help="delete the done markers of corrupt episodes so that "
                                "`wam4d extract --resume` rewrites them")
    p.set_defaults(target="wam4d.store.cli:cli_cache", section=None)

    p = _command(sub, "train", "train a world action model (baseline / cached / online)", [
        "wam4d train --train.mode=baseline --train.steps 200",
        "wam4d train --train.lr 3e-4 --train.align.layer -1",
        "wam4d train --sweep align.layer=1,2,3",
        "wam4d train --resume            # continue from the last checkpoint",
        "wam4d train --train.backbone=wan --store.latents=true   # the VAE's latents encoded once"],
        sections=("train", "store"))
    _add_common(p, resumable=True)
    p.add_argument("--sweep", action="append", default=[], metavar="KEY=V1,V2",
                   help="one run per value (combinations when repeated), e.g. "
                        "--sweep align.layer=1,2,3; runs go to <train.output>/<key>=<value>")
    p.set_defaults(target="wam4d.train.cli:cli_train", section=("train", "store"))

    p = _command(sub, "eval", "closed-loop rollouts, perturbations and analyses", [
        "wam4d eval --list-perturbations",
        "wam4d eval --eval.checkpoint=runs/default/train",
        "wam4d eval suite --eval.level 3",
        "wam4d eval probe --resume"],
        sections=("eval",), details="analyses (ANALYSIS):\n" + "\n".join(
            f"  {name:18s} {text}" for name, text in ANALYSIS_SUMMARIES.items()))
    _add_common(p, resumable=True)
    p.add_argument("--list-perturbations", action="store_true",
                   help="print the perturbation dimensions, what each changes per level, and exit")
    p.add_argument("analysis", nargs="?", default="rollouts", choices=ANALYSES.names(),
                   metavar="ANALYSIS", help="what to run, one of the analyses above "
                                            "(default: rollouts)")
    p.set_defaults(target="wam4d.analysis.run:cli_eval", section="eval")

    p = _command(sub, "bench", "benchmarks (cost: baseline vs cached vs online step)", [
        "wam4d bench cost",
        "wam4d bench cost --overwrite --bench.modes=[baseline,cached]"],
        sections=("bench",))
    _add_common(p, resumable=True)
    p.add_argument("what", choices=["cost"],
                   help="cost: time and peak memory of a training step in each of bench.modes; "
                        "writes <bench.output>/cost.json and cost.md")
    p.set_defaults(target="wam4d.bench.cost:cli_bench", section="bench")

    p = _command(sub, "export", "write a checkpoint as a LeRobot pretrained-policy folder", [
        "wam4d export runs/default/train --to runs/default/lerobot_policy",
        "wam4d export runs/default/train/checkpoints/step_0002000.pt --to DIR --n-action-steps 4"],
        details="LeRobot evaluates it through the plugin lerobot_policy_wam4d, which it finds "
                "by itself:\n  lerobot-eval --policy.path=DIR --env.type=...")
    p.add_argument("checkpoint", type=Path, help="a run folder (its latest checkpoint) or a step_*.pt")
    p.add_argument("--to", type=Path, required=True, help="the folder to write")
    p.add_argument("--overwrite", action="store_true", help="replace a folder wam4d export wrote")
    p.add_argument("--n-action-steps", type=int, default=0,
                   help="actions of a chunk run before the next prediction (default 0: all)")
    p.add_argument("--flow-steps", type=int, default=10, help="flow integration steps per chunk")
    p.set_defaults(target="wam4d.cli.export:cli_export", section=None)

    p = _command(sub, "run", "the whole pipeline on pipeline.yaml, skipping finished stages", [
        "wam4d run",
        "wam4d run --from train          # redo training and everything after it",
        "wam4d run --run.profile=tiny --run.root=runs/tiny --train.steps=20"],
        sections=("run",), key_note=RUN_NOTE)
    _add_common(p)
    p.add_argument("--from", dest="from_stage", default=None,
                   choices=["collect", "extract", "train", "eval", "bench", "report"],
                   help="redo this stage and every later one (default: only what changed)")
    p.set_defaults(target="wam4d.cli.run:cli_run", section="*")

    p = _command(sub, "compare", "train and evaluate the arms of an experiment; one report", [
        "wam4d compare experiments/metaworld_cpu.yaml --dry-run",
        "wam4d compare experiments/metaworld_cpu.yaml            # run or resume it",
        "wam4d compare experiments/metaworld_cpu.yaml --report-only",
        "wam4d compare experiments/metaworld_cpu_v2.yaml --power-from results/metaworld_cpu_v2/study"])
    p.add_argument("experiment", type=Path, help="EXPERIMENT.yaml (see experiments/README.md)")
    p.add_argument("--out", type=Path, default=None,
                   help="results folder (report, plots, data); default: the experiment's results_dir")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--dry-run", action="store_true",
                   help="list every step and whether it is finished; run nothing")
    g.add_argument("--report-only", action="store_true",
                   help="rebuild the report from the finished steps; run nothing")
    g.add_argument("--power-from", type=Path, default=None, metavar="RESULTS_DIR",
                   help="size this experiment from a finished pilot or study's kept runs: seed and "
                        "episode variance per contrast, seeds and episodes per task for 80 %% power "
                        "(paired t over seeds); run nothing")
    p.add_argument("--effect", type=float, default=8.8, metavar="POINTS",
                   help="with --power-from: the success difference to detect, in points (default "
                        "8.8, the paper's LIBERO-Plus average gain)")
    p.add_argument("--stand-in", nargs=2, default=None, metavar=("ARM", "OTHER"),
                   help="with --power-from: size every contrast from these two arms of the source, "
                        "whose expected difference is 0 (for a design whose arms have no runs yet)")
    p.add_argument("--commit", action="store_true",
                   help="git-commit the results folder after every finished evaluation step")
    p.set_defaults(target="wam4d.compare.run:cli_compare", section=None)
    return parser


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def split_overrides(argv: list[str]) -> tuple[list[str], list[str]]:
    """Separate dotted overrides from ordinary arguments; each override as ``--a.b=c``.

    ``--a.b c`` takes the next argument as the value, unless that looks like an
    option: a value starting with '-' is taken only when it is a number
    (``--train.align.layer -1``); anything else must be written ``--a.b=-x``.
    """
    plain: list[str] = []
    overrides: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        name, sep, _ = arg[2:].partition("=") if arg.startswith("--") else ("", "", "")
        i += 1
        if "." not in name:
            plain.append(arg)
        elif sep:
            overrides.append(arg)
        elif i < len(argv) and (not argv[i].startswith("-") or _is_number(argv[i])):
            overrides.append(f"{arg}={argv[i]}")
            i += 1
        else:
            after = f" ({argv[i]!r} looks like an option)" if i < len(argv) else ""
            raise ConfigError(f"override {arg} has no value{after}; write {arg}=VALUE "
                              f"(a value starting with '-' needs the '=')")
    return plain, overrides


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        plain, overrides = split_overrides(argv)
    except ConfigError as err:
        sub = _subparser(parser, argv)
        sub.print_usage(sys.stderr)
        print(f"{sub.prog}: error: {err}", file=sys.stderr)
        return 2
    args = parser.parse_args(plain)
    if args.command is None:
        parser.print_help()
        return 0
    prog = getattr(args, "prog", f"wam4d {args.command}")
    try:
        sections: list[Any] = [None]
        if args.section is not None:
            path = getattr(args, "config", None) or default_config_path()
            cfg: PipelineConfig = with_extract_weights(load_pipeline(path, overrides))
            names = args.section if isinstance(args.section, tuple) else (args.section,)
            sections = [cfg] if args.section == "*" else [getattr(cfg, n) for n in names]
            args.given = given_keys(path, overrides)
            if not any(getattr(args, flag, False) for flag in LISTING_FLAGS):
                check_inputs(args.command, cfg, args)
        elif overrides:
            raise ConfigError(f"{' '.join(overrides)}: this command reads no pipeline.yaml, so it "
                              "takes no --SECTION.KEY overrides; leave them out")
        result = _handler(args.target)(*sections, args)
    except ShardDone as done:  # this rank's share of a sharded eval is recorded
        print(f"{prog}: {done}", file=sys.stderr)
        return 0
    except (ConfigError, UnknownNameError, Wam4dError) as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        how = ("re-run with --resume to continue" if hasattr(args, "resume")
               else "re-run the same command to continue")
        print(f"{prog}: interrupted; {how}", file=sys.stderr)
        return 130
    return int(result or 0)


def _subparser(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.ArgumentParser:
    """The (sub)parser of the command words in ``argv`` (``extract viz`` -> its parser)."""
    words = iter(a for a in argv if not a.startswith("-"))
    while True:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        word = next(words, None)
        if not subs or word not in subs[0].choices:
            return parser
        parser = subs[0].choices[word]


if __name__ == "__main__":
    sys.exit(main())
