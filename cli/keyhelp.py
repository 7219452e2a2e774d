"""A stage's configuration keys in its ``--help``: one group per section, nested sections apart.

Each key is listed as the override that sets it (``--train.steps INT``) with its
field's ``doc=``, its built-in default and its range, read from the config
dataclasses (:mod:`wam4d.config`) when the help is printed. Nothing here imports
more than the configuration, so ``--help`` stays instant.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import textwrap
import types
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

from wam4d.config import PipelineConfig

MAX_WIDTH = 100  # help never wider than this, whatever the terminal


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions and epilogs kept as written; options wrapped to at most 100 columns."""

    def __init__(self, prog: str, indent_increment: int = 2, max_help_position: int = 34,
                 width: int | None = None) -> None:
        if width is None:
            width = min(shutil.get_terminal_size().columns, MAX_WIDTH) - 2
        super().__init__(prog, indent_increment, max_help_position, width)


def section_class(name: str) -> type:
    """The dataclass of pipeline section ``name`` (``train``, ``store``, ...)."""
    return get_type_hints(PipelineConfig)[name]


def format_value(value: Any) -> str:
    """A default as it is written in pipeline.yaml or on the command line."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return value if value else "''"
    if isinstance(value, tuple | list):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {format_value(v)}" for k, v in value.items()) + "}"
    return str(value)


def metavar(tp: Any) -> str:
    """What a key takes: INT, FLOAT, BOOL, STR, LIST, MAP or the ``{choices}`` of a Literal."""
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        return metavar(next(a for a in get_args(tp) if a is not type(None)))
    if origin is Literal:
        return "{" + ",".join(map(str, get_args(tp))) + "}"
    if origin is tuple:
        return "LIST"
    if origin is dict:
        return "MAP"
    return {bool: "BOOL", int: "INT", float: "FLOAT", str: "STR"}.get(tp, "VALUE")


def key_help(f: dataclasses.Field, default: Any) -> str:
    """``doc (default: X, >= min, <= max, items from a|b)`` of one field."""
    meta = f.metadata
    notes = [f"default: {format_value(default)}"]
    if "min" in meta:
        notes.append(f">= {meta['min']}")
    if "max" in meta:
        notes.append(f"<= {meta['max']}")
    if "choices" in meta:
        notes.append("items from " + "|".join(map(str, meta["choices"])))
    doc = meta.get("doc", "")
    return (f"{doc} ({', '.join(notes)})" if doc else f"({', '.join(notes)})").replace("%", "%%")


def key_groups(section: str) -> list[tuple[str, str, list[argparse.Action]]]:
    """(title, description, actions) for section ``section`` and each section nested in it."""
    groups: list[tuple[str, str, list[argparse.Action]]] = []

    def walk(cls: type, dotted: str) -> None:
        hints, defaults = get_type_hints(cls), cls()
        actions: list[argparse.Action] = []
        nested = []
        for f in dataclasses.fields(cls):
            tp = hints[f.name]
            if dataclasses.is_dataclass(tp):
                nested.append((tp, f"{dotted}.{f.name}"))
                continue
            actions.append(argparse.Action([f"--{dotted}.{f.name}"], dest=f"{dotted}.{f.name}",
                                           metavar=metavar(tp),
                                           help=key_help(f, getattr(defaults, f.name))))
        summary = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""
        where = f"pipeline.yaml `{dotted}:`, or --{dotted}.KEY=VALUE (built-in defaults shown)"
        groups.append((f"{dotted} settings", f"{summary}\n{where}" if summary else where, actions))
        for tp, name in nested:
            walk(tp, name)

    walk(section_class(section), section)
    return groups


def add_key_groups(formatter: argparse.HelpFormatter, sections: tuple[str, ...]) -> None:
    """Append the key groups of ``sections`` to ``formatter`` (in :meth:`format_help`)."""
    width = max(formatter._width - 2, 40)
    for section in sections:
        for title, description, actions in key_groups(section):
            formatter.start_section(title)
            text = "\n".join(textwrap.fill(line, width) for line in description.splitlines())
            formatter.add_text(text)
            formatter.add_arguments(actions)
            formatter.end_section()
