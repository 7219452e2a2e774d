"""The ``wam4d`` command line.

Every subcommand reads ``pipeline.yaml`` (``--config``), applies dotted
overrides (``--train.steps=100``) and hands its stage only its own section.
Handlers are imported lazily so that ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from wam4d.config import ConfigError, PipelineConfig, load_pipeline
from wam4d.errors import Wam4dError
from wam4d.registry import UnknownNameError

EPILOG = (
    "Any pipeline.yaml value can be overridden: --SECTION.KEY=VALUE\n"
    "  e.g. --collect.episodes_per_task=5 --train.align.layer=2"
)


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


def build_parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(
        prog="wam4d", formatter_class=fmt, epilog=EPILOG,
        description="4D-WAM pipeline: collect demos, extract teacher features into a cache,\n"
                    "train world action models, evaluate and benchmark them.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("collect", help="record scripted Meta-World demos as a LeRobotDataset",
                       epilog=EPILOG, formatter_class=fmt)
    _add_common(p, resumable=True)
    p.add_argument("--list-tasks", action="store_true", help="print the available tasks and exit")
    p.set_defaults(target="wam4d.eval.collect:cli_collect", section="collect")

    p = sub.add_parser("extract", help="run a frozen teacher over a dataset into a feature cache",
                       epilog=EPILOG, formatter_class=fmt)
    _add_common(p, resumable=True)
    p.add_argument("--list-teachers", action="store_true", help="print the teachers and exit")
    esub = p.add_subparsers(dest="action", metavar="ACTION")
    v = esub.add_parser("viz", help="draw one episode's tracks (PNG) and export them (.ply)")
    _add_common(v)
    v.add_argument("--episode", type=int, default=0)
    v.add_argument("--out", type=Path, default=None, help="output directory")
    p.set_defaults(target="wam4d.extract.job:cli_extract", section=("extract", "store"))

    p = sub.add_parser("cache", help="inspect or verify a feature cache")
    csub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    for name, text in (("info", "provenance, layout and completeness"),
                       ("verify", "re-read every episode; non-zero exit on any problem")):
        c = csub.add_parser(name, help=text)
        c.add_argument("path", type=Path)
        if name == "verify":
            c.add_argument("--drop-corrupt", action="store_true",
                           help="delete the done markers of corrupt episodes so that "
                                "`wam4d extract --resume` rewrites them")
    p.set_defaults(target="wam4d.store.cli:cli_cache", section=None)

    p = sub.add_parser("train", help="train a world action model (baseline / cached / online)",
                       epilog=EPILOG, formatter_class=fmt)
    _add_common(p, resumable=True)
    p.add_argument("--sweep", action="append", default=[], metavar="KEY=V1,V2",
                   help="one run per value (combinations when repeated), e.g. "
                        "--sweep align.layer=1,2,3; runs go to <train.output>/<key>=<value>")
    p.set_defaults(target="wam4d.train.trainer:cli_train", section="train")

    p = sub.add_parser("eval", help="closed-loop rollouts, perturbations and analyses",
                       epilog=EPILOG, formatter_class=fmt)
    _add_common(p, resumable=True)
    p.add_argument("--list-perturbations", action="store_true")
    p.add_argument("analysis", nargs="?", default="rollouts",
                   choices=["rollouts", "suite", "clean2rand", "viz-perturbations", "videopred",
                            "probe", "similarity"],
                   help="what to run (default: rollouts)")
    p.set_defaults(target="wam4d.eval.cli:cli_eval", section="eval")

    p = sub.add_parser("bench", help="benchmarks (cost: baseline vs cached vs online step)",
                       epilog=EPILOG, formatter_class=fmt)
    _add_common(p, resumable=True)
    p.add_argument("what", choices=["cost"])
    p.set_defaults(target="wam4d.train.cost:cli_bench", section="bench")

    p = sub.add_parser("run", help="the whole pipeline on pipeline.yaml, skipping finished stages",
                       epilog=EPILOG, formatter_class=fmt)
    _add_common(p)
    p.add_argument("--from", dest="from_stage", default=None,
                   choices=["collect", "extract", "train", "eval", "bench", "report"],
                   help="redo this stage and every later one")
    p.set_defaults(target="wam4d.pipeline_run:cli_run", section="*")

    p = sub.add_parser("compare", help="train and evaluate the arms of an experiment; one report")
    p.add_argument("experiment", type=Path, help="EXPERIMENT.yaml")
    p.add_argument("--out", type=Path, default=None,
                   help="results folder (report, plots, data); default: the experiment's results_dir")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--dry-run", action="store_true",
                   help="list every step and whether it is finished; run nothing")
    g.add_argument("--report-only", action="store_true",
                   help="rebuild the report from the finished steps; run nothing")
    p.add_argument("--commit", action="store_true",
                   help="git-commit the results folder after every finished evaluation step")
    p.set_defaults(target="wam4d.compare:cli_compare", section=None)
    return parser


def split_overrides(argv: list[str]) -> tuple[list[str], list[str]]:
    """Separate ``--a.b=c`` overrides from ordinary arguments."""
    plain, overrides = [], []
    for arg in argv:
        name = arg[2:].split("=", 1)[0] if arg.startswith("--") else ""
        (overrides if "." in name and "=" in arg else plain).append(arg)
    return plain, overrides


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    argv = list(sys.argv[1:] if argv is None else argv)
    plain, overrides = split_overrides(argv)
    parser = build_parser()
    args = parser.parse_args(plain)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        sections: list[Any] = [None]
        if args.section is not None:
            path = getattr(args, "config", None) or default_config_path()
            cfg: PipelineConfig = load_pipeline(path, overrides)
            names = args.section if isinstance(args.section, tuple) else (args.section,)
            sections = [cfg] if args.section == "*" else [getattr(cfg, n) for n in names]
        elif overrides:
            raise ConfigError(f"'wam4d {args.command}' takes no config overrides: {overrides}")
        result = _handler(args.target)(*sections, args)
    except (ConfigError, UnknownNameError, Wam4dError) as err:
        print(f"wam4d {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"wam4d {args.command}: interrupted; re-run with --resume to continue",
              file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
