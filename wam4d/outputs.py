"""Stage output folders: marked when wam4d creates them, deleted only when so marked.

``--overwrite`` (and ``wam4d run`` redoing a stage, and collect's re-assembly)
deletes a stage's output folder. Every stage writes :data:`MARKER` into an
output folder it creates, naming the stage and the folder's real path (symbolic
links resolved). :func:`remove_output` deletes a folder only when that marker
names the same stage and this very folder (a marker copied or moved elsewhere
vouches for nothing), when no other wam4d output lies inside it, and when it
neither is nor contains an input of the command; anything else is refused with
a message saying what to do. Scratch folders beside an output (the
``<out>.wam4d-deleting`` of an interrupted delete, collect's ``<out>.assembling``)
are deleted only when they hold wam4d's marker for that output.
:func:`check_apart` refuses, before a stage writes anything, an output that is,
contains or lies inside one of the stage's inputs.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from wam4d import writer_lock
from wam4d.errors import Wam4dError
from wam4d.provenance import write_text_atomic
from wam4d.writer_lock import LOCK_NAME

MARKER = "wam4d_output.json"
TRASH_SUFFIX = ".wam4d-deleting"
# Until 2026-12 collect marked its dataset inside ``<out>.assembling`` before renaming it into
# place, so such a dataset's marker records that scratch path: it still counts as the dataset's.
LEGACY_SCRATCH = {"collect": ".assembling"}
_FIX = ("choose another output path, or delete the folder yourself if you are sure it is "
        "disposable")


def claim_output(path: str | Path, stage: str, *, final: str | Path | None = None) -> None:
    """Create ``path`` if needed and mark it as the output of ``wam4d <stage>``.

    ``final``: the path the folder will have once renamed into place (a folder built aside);
    the marker records that path, so that it vouches for the folder only there.
    """
    path = Path(path)
    marker = {"stage": stage, "path": str(Path(final or path).resolve())}
    write_text_atomic(path / MARKER, json.dumps(marker, indent=2))


def read_marker(path: str | Path) -> dict[str, Any] | None:
    """The marker in folder ``path`` as a mapping, or None when there is no readable one."""
    try:
        doc = json.loads((Path(path) / MARKER).read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def output_stage(path: str | Path) -> str | None:
    """The stage named by the marker in ``path``, or None when there is no readable marker."""
    stage = (read_marker(path) or {}).get("stage")
    return stage if isinstance(stage, str) else None


def has_content(path: str | Path) -> bool:
    """True when ``path`` exists and holds anything besides the marker and the writer lock."""
    path = Path(path)
    if not path.exists():
        return False
    if not path.is_dir():
        return True
    return any(p.name not in (MARKER, LOCK_NAME) for p in path.iterdir())


def marker_problem(folder: str | Path, stage: str, made_for: str | Path | None = None) -> str | None:
    """Why ``folder`` is not marked as the ``wam4d <stage>`` output at ``made_for`` (default:
    the folder's own real path), or None when it is."""
    folder = Path(folder)
    expect = str(Path(made_for or folder).resolve())
    doc = read_marker(folder)
    found = doc.get("stage") if doc else None
    if not isinstance(found, str):
        return (f"it has no {MARKER} naming it a `wam4d {stage}` output (it is another folder, or "
                "one written before wam4d marked its outputs)")
    if found != stage:
        return f"it is the output of `wam4d {found}`, not of `wam4d {stage}`"
    recorded = doc.get("path")
    legacy = expect + LEGACY_SCRATCH.get(stage, "\0")
    if recorded not in (expect, legacy):
        return (f"its {MARKER} was written for {recorded}, not for {expect} (it was copied or "
                "moved here, so it does not vouch for this folder)")
    return None


def nested_outputs(folder: str | Path) -> list[tuple[Path, dict[str, Any]]]:
    """Every folder below ``folder`` (symbolic links not followed) holding a wam4d marker."""
    found = []
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        if MARKER in files and Path(root) != Path(folder):
            found.append((Path(root), read_marker(root) or {}))
    return found


def _describe(doc: dict[str, Any]) -> str:
    stage = doc.get("stage")
    return f"the output of `wam4d {stage}`" if isinstance(stage, str) else f"a folder with a {MARKER}"


def _check_inputs(path: Path, target: Path, stage: str, inputs: Iterable[str | Path]) -> None:
    for item in inputs:
        if not str(item):
            continue
        src = Path(item).resolve()
        if target == src or target in src.parents:
            raise Wam4dError(f"{path}: refusing to delete it: it is or contains "
                             f"{src}, an input of this `wam4d {stage}`; choose another output path")


def check_removable(path: str | Path, stage: str, inputs: Iterable[str | Path] = ()) -> None:
    """Raise unless :func:`remove_output` may delete ``path`` (it does not delete anything)."""
    path = Path(path)
    if path.is_symlink():
        raise Wam4dError(f"{path}: refusing to delete it: it is a symbolic link; give the output "
                         "folder's own path")
    target = path.resolve()
    if not target.name:
        raise Wam4dError(f"{path}: refusing to delete it: it is the file system's root; choose "
                         "another output path")
    check_scratch(trash_path(target), stage, target)
    if not target.exists():
        return
    _check_inputs(path, target, stage, inputs)
    if not target.is_dir():
        raise Wam4dError(f"{path}: refusing to delete it: it is a file, not a "
                         f"`wam4d {stage}` output folder; choose another output path")
    if not has_content(target):
        return
    why = marker_problem(target, stage)
    if why is not None:
        raise Wam4dError(f"{path}: refusing to delete it: {why}; {_FIX}")
    nested = nested_outputs(target)
    if nested:
        inner, doc = nested[0]
        raise Wam4dError(f"{path}: refusing to delete it: it holds {inner}, {_describe(doc)}, which "
                         "would be deleted with it; move that folder out first, or choose another "
                         "output path")


def check_scratch(path: str | Path, stage: str, output: str | Path) -> None:
    """Raise unless the scratch folder ``path`` beside ``output`` is wam4d's own (marked by
    ``wam4d <stage>`` for ``output``) or absent or empty; it does not delete anything."""
    path = Path(path)
    fix = "move it away, or delete it yourself if it is disposable, then run the command again"
    what = f"wam4d keeps scratch of {output} under this name"
    if path.is_symlink():
        raise Wam4dError(f"{path}: refusing to delete it: it is a symbolic link, not the scratch "
                         f"folder wam4d made ({what}); {fix}")
    if not path.exists():
        return
    if not path.is_dir():
        raise Wam4dError(f"{path}: refusing to delete it: it is a file ({what}); {fix}")
    if not has_content(path):
        return
    why = marker_problem(path, stage, output)
    if why is None:
        others = [(p, d) for p, d in nested_outputs(path) if marker_problem(p, stage, output)]
        if others:
            why = f"it holds {others[0][0]}, {_describe(others[0][1])}"
    if why is not None:
        raise Wam4dError(f"{path}: refusing to delete it: {what}, but {why}; {fix}")


def remove_scratch(path: str | Path, stage: str, output: str | Path) -> None:
    """Delete the scratch folder ``path`` of ``output`` after :func:`check_scratch`."""
    check_scratch(path, stage, output)
    if Path(path).exists():
        _delete(Path(path))


def remove_output(path: str | Path, stage: str, inputs: Iterable[str | Path] = ()) -> None:
    """Delete the output folder ``path`` of ``wam4d <stage>`` after :func:`check_removable`.

    The folder is first renamed aside, so that an interruption leaves either the
    whole folder or none of it (the renamed leftover, still marked, is deleted on
    the next call).
    """
    inputs = list(inputs)
    check_removable(path, stage, inputs)
    target = Path(path).resolve()
    trash = trash_path(target)
    remove_scratch(trash, stage, target)
    if target.exists():
        os.replace(target, trash)
        _delete(trash)


def trash_path(target: Path) -> Path:
    """Where :func:`remove_output` renames the folder ``target`` (a real path) before deleting it."""
    return target.with_name(target.name + TRASH_SUFFIX)


def _delete(folder: Path) -> None:
    """Delete ``folder``, its marker last: an interrupted delete leaves a folder still marked."""
    for child in folder.iterdir():
        if child.name == MARKER:
            continue
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child)
        else:
            child.unlink()
    (folder / MARKER).unlink(missing_ok=True)
    folder.rmdir()


def check_apart(output: str | Path, field: str, inputs: Mapping[str, str | Path]) -> None:
    """Raise, before a stage writes anything, when its output ``output`` (config ``field``) is,
    contains or lies inside one of ``inputs`` (config field -> path; empty paths are skipped)."""
    out = Path(output).resolve()
    for name, item in inputs.items():
        if not str(item):
            continue
        src = Path(item).resolve()
        how = ("is" if out == src else "contains" if out in src.parents else
               "lies inside" if src in out.parents else "")
        if how:
            raise Wam4dError(f"{field}: {output} {how} {name} ({item}), which this command reads; "
                             f"a stage never writes into its own input: choose an output path apart "
                             f"from {item}")


def prepare_output(output: str | Path, field: str, stage: str, inputs: Mapping[str, str | Path],
                   removable: Iterable[str | Path], *, resume: bool, overwrite: bool,
                   writer: bool = True, barrier: Callable[[], None] = lambda: None) -> bool:
    """Check the output folder ``output`` (config ``field``) before ``wam4d <stage>`` writes
    anything, and hold it; whether the run there continues.

    It must lie apart from each of ``inputs`` (:func:`check_apart`). A folder there is held
    with the writer lock by the process that writes (``writer``): no second writer, no delete
    under it. ``overwrite`` empties a used one (:func:`check_removable` against ``removable`` on
    every process, so that all of them stop alike; the writer deletes it between two
    ``barrier`` calls); a used one is refused without ``resume``.
    """
    path = Path(output)
    check_apart(output, field, inputs)
    if writer and path.is_dir():
        writer_lock.hold(path, field)
    used = has_content(path)
    if used and overwrite:
        removable = list(removable)
        check_removable(path, stage, removable)
        barrier()
        if writer:
            remove_output(path, stage, removable)
        barrier()
        return False
    if used and not resume:
        raise Wam4dError(f"{field}: {path} already holds a run; pass --resume to continue it "
                         "or --overwrite to delete it first")
    return used
