"""Typed, frozen configuration objects built from plain mappings.

Every section of ``pipeline.yaml`` is a frozen dataclass. :func:`build` turns a
mapping into one, failing loudly on unknown keys (listing the valid ones), on
values of the wrong type and on values outside the range a field declares in
its metadata (``min``, ``max``, ``choices``); a float must be finite and an
integer within :data:`INT_LIMIT` whatever its field declares. Nested
dataclasses, tuples, ``Literal`` and optional fields are supported; that is all
the pipeline needs. :func:`load_yaml` reads a config file strictly: a syntax
error or a key given twice names the file and the line, and ``1e-3`` is a number
(plain YAML 1.1 reads it as a string, as it wants a dot: ``1.0e-3``);
:func:`read_config_text` refuses a folder or a binary file by name.
:func:`path_component` checks a value used as one folder name (``eval.name``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import types
import typing
from collections.abc import Mapping, Sequence
from functools import cache
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

T = TypeVar("T")

# No integer field holds more: seeds, counts and sizes go to C ints, numpy and torch (a 32-bit
# signed range); a field that needs a tighter bound declares ``max``.
INT_LIMIT = 2**31 - 1


class ConfigError(ValueError):
    """A configuration value is unknown, mistyped or out of range."""


def build(cls: type[T], data: Mapping[str, Any] | None, where: str) -> T:
    """Build dataclass ``cls`` from ``data``; ``where`` names the section in errors."""
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping of keys to values, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {', '.join(map(str, unknown))}; valid keys are: {', '.join(sorted(fields))}"
        )
    hints = get_type_hints(cls)
    kwargs = {
        name: _coerce(hints[name], value, f"{where}.{name}") for name, value in data.items()
    }
    obj = cls(**kwargs)
    for name, f in fields.items():
        _check_range(getattr(obj, name), f.metadata, f"{where}.{name}")
    check = getattr(obj, "check", None)
    if callable(check):
        check(where)
    return obj


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(tp: Any, value: Any, where: str) -> Any:
    """``value`` as a value of type ``tp``, or a ConfigError that names ``where``."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        return _coerce_union(get_args(tp), value, where)
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(repr, choices))}")
        return value
    if origin is tuple:
        return _coerce_tuple(get_args(tp), value, where)
    if origin in (dict, Mapping, typing.Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return dict(value)
    if dataclasses.is_dataclass(tp):
        return build(tp, value, where)
    scalar = _SCALARS.get(tp) if isinstance(tp, type) else None
    if scalar is None:
        raise ConfigError(f"{where}: unsupported field type {_type_name(tp)}")
    return scalar(value, where)


def _coerce_union(options: tuple[Any, ...], value: Any, where: str) -> Any:
    """The first option ``value`` fits (None where allowed); else the last option's error."""
    if value is None and type(None) in options:
        return None
    errors = []
    for option in options:
        if option is type(None):
            continue
        try:
            return _coerce(option, value, where)
        except ConfigError as err:
            errors.append(str(err))
    raise ConfigError(errors[-1] if errors else f"{where}: got {value!r}")


def _coerce_tuple(args: tuple[Any, ...], value: Any, where: str) -> tuple[Any, ...]:
    """A list as ``tuple[X, ...]`` (any length) or ``tuple[X, Y]`` (exactly that many)."""
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise ConfigError(f"{where}: expected a list, got {value!r}")
    if len(args) == 2 and args[1] is Ellipsis:
        return tuple(_coerce(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
    if len(args) != len(value):
        raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)} ({value!r})")
    return tuple(_coerce(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))


def _coerce_bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    return value


def _coerce_int(value: Any, where: str) -> int:
    """An integer (not a bool) within :data:`INT_LIMIT`."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if abs(value) > INT_LIMIT:
        raise ConfigError(f"{where}: {value!r} is out of range; wam4d's integers lie within "
                          f"-{INT_LIMIT}..{INT_LIMIT}")
    return value


def _coerce_float(value: Any, where: str) -> float:
    """A finite number (an integer is taken as a float; a bool is not)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _coerce_str(value: Any, where: str) -> str:
    if not isinstance(value, str):
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    return value


_SCALARS = {bool: _coerce_bool, int: _coerce_int, float: _coerce_float, str: _coerce_str}


def _check_range(value: Any, meta: Mapping[str, Any], where: str) -> None:
    if value is None:
        return
    items = value if isinstance(value, tuple) else (value,)
    for item in items:
        if "choices" in meta and item not in meta["choices"]:
            raise ConfigError(f"{where}: {item!r} is not one of {', '.join(map(str, meta['choices']))}")
        if not isinstance(item, int | float) or isinstance(item, bool):
            continue
        if "min" in meta and item < meta["min"]:
            raise ConfigError(f"{where}: {item!r} is below the minimum {meta['min']}")
        if "max" in meta and item > meta["max"]:
            raise ConfigError(f"{where}: {item!r} is above the maximum {meta['max']}")


def field(default: Any, *, min: float | None = None, max: float | None = None,
          choices: Sequence[Any] | None = None, doc: str = "",
          result: bool | str | Sequence[str] = True, resume: bool = False) -> Any:
    """A dataclass field with a default, an optional range, a one-line doc, and whether it
    defines the result (or which analyses' results; ``"unless-default"``: only when set to
    another value than its default) and may change on resume (:mod:`wam4d.fingerprint`)."""
    if isinstance(result, str) and result != "unless-default":
        raise ValueError(f"field result={result!r}: True, False, 'unless-default' or analysis names")
    declared = result if isinstance(result, bool | str) else tuple(result)
    meta: dict[str, Any] = {"doc": doc, "result": declared, "resume": resume}
    if min is not None:
        meta["min"] = min
    if max is not None:
        meta["max"] = max
    if choices is not None:
        meta["choices"] = tuple(choices)
    if isinstance(default, list | dict):
        frozen = tuple(default) if isinstance(default, list) else dict(default)
        return dataclasses.field(default_factory=lambda: frozen, metadata=meta)
    if dataclasses.is_dataclass(default):
        return dataclasses.field(default_factory=lambda: default, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def to_dict(obj: Any) -> Any:
    """Plain (YAML/JSON-safe) form of a config object: tuples become lists."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Mapping):
        return {str(k): to_dict(v) for k, v in obj.items()}
    return obj


def apply_override(raw: dict[str, Any], dotted: str, value: Any) -> None:
    """Set ``raw[a][b][c] = value`` for ``dotted == "a.b.c"``, creating levels."""
    keys = dotted.split(".")
    node = raw
    for key in keys[:-1]:
        nxt = node.get(key)
        if nxt is None:
            nxt = node[key] = {}
        if not isinstance(nxt, dict):
            raise ConfigError(f"override {dotted}: {key} is not a section")
        node = nxt
    node[keys[-1]] = value


def check_sections(cls: type, data: Any, where: str) -> None:
    """Refuse a plain value where ``cls`` has a section, e.g. ``train: 5`` in a file.

    Run on a file's contents before command-line overrides are merged in, so the
    error names the file rather than the override that would trip over it.
    """
    if not isinstance(data, Mapping):
        return
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp, value = hints[f.name], data.get(f.name)
        if f.name not in data or not dataclasses.is_dataclass(tp) or value is None:
            continue
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: {f.name}: expected a section (a mapping of keys to "
                              f"values), got {value!r}")
        check_sections(tp, value, f"{where}: {f.name}")


@cache
def _strict_loader() -> type:
    """YAML's safe loader, refusing a mapping that gives one key twice (PyYAML is imported
    here, so that configs built in code need no YAML library)."""
    import yaml

    class StrictLoader(yaml.SafeLoader):
        pass

    def unique_mapping(loader: StrictLoader, node: yaml.MappingNode) -> dict[Any, Any]:
        first: dict[Any, int] = {}
        for key_node, _ in node.value:
            key = loader.construct_object(key_node, deep=True)
            try:
                seen = key in first
            except TypeError:  # an unhashable key: construct_mapping reports it
                continue
            if seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} given twice (first on line {first[key] + 1}); give it once",
                    key_node.start_mark)
            first[key] = key_node.start_mark.line
        return loader.construct_mapping(node, deep=True)

    StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, unique_mapping)
    # Exponent notation without a dot (1e-3, -2E4) is a float, as in YAML 1.2 and Python.
    StrictLoader.add_implicit_resolver("tag:yaml.org,2002:float",
                                       re.compile(r"^[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)[eE][-+]?[0-9]+$"),
                                       list("-+0123456789."))
    return StrictLoader


def read_config_text(path: str | Path) -> str:
    """The text of the YAML file ``path``; a missing file, a folder, unreadable or non-text
    bytes are a :class:`ConfigError` naming the file and the fix."""
    path = Path(path)
    fix = ("give --config a pipeline.yaml file (./pipeline.yaml, read when --config is not "
           "given, must be one too)")
    if not path.exists():
        raise ConfigError(f"{path}: config file not found")
    if path.is_dir():
        raise ConfigError(f"{path}: is a directory, not a config file; {fix}")
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: is not a text (UTF-8) YAML file (byte {err.start} cannot be "
                          f"decoded); {fix}") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot be read ({err.strerror or err}); {fix}") from None


def path_component(value: str, where: str) -> str:
    """``value`` when it can name one folder inside another; else a :class:`ConfigError`
    naming ``where``: it must not be empty, ``.`` or ``..``, nor hold a path separator or
    NUL (``../../x`` would put results outside their folder)."""
    seps = {"/", "\\", os.sep, os.altsep or "/", "\0"}
    why = ("it is empty" if not value.strip() else
           "it is not a name but the folder itself or its parent" if value.strip() in (".", "..") else
           "it holds a path separator or NUL" if any(c in value for c in seps) else "")
    if why:
        raise ConfigError(f"{where}: {value!r} names a folder, but {why}; give one plain name "
                          "(letters, digits, '_', '-', '.'), not a path")
    return value


def load_yaml(text: str, where: str) -> Any:
    """Parse YAML ``text`` (from ``where``, a file name); errors name it and the line."""
    import yaml

    try:
        return yaml.load(text, Loader=_strict_loader())  # noqa: S506 - a SafeLoader subclass
    except yaml.MarkedYAMLError as err:
        mark = err.problem_mark or err.context_mark
        at = f", line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        what = " ".join(x for x in (err.context, err.problem) if x)
        raise ConfigError(f"{where}{at}: invalid YAML: {what}") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"{where}: invalid YAML: {err}") from None
