"""Stage output folders: marked when wam4d creates them, deleted only when so marked.

``--overwrite`` (and ``wam4d run`` redoing a stage) deletes a stage's output
folder. To make sure that only folders wam4d itself made are ever deleted,
every stage writes :data:`MARKER` into its output folder when it creates it,
naming the stage. :func:`remove_output` deletes a folder only when that marker
names the same stage and the folder neither is nor contains an input of the
command; anything else is refused with a message saying what to do.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterable
from pathlib import Path

from wam4d.errors import Wam4dError
from wam4d.provenance import write_json_atomic

MARKER = "wam4d_output.json"
TRASH_SUFFIX = ".wam4d-deleting"


def claim_output(path: str | Path, stage: str) -> None:
    """Create ``path`` if needed and mark it as the output of ``wam4d <stage>``."""
    path = Path(path)
    write_json_atomic(path / MARKER, {"stage": stage, "path": str(path.resolve())})


def output_stage(path: str | Path) -> str | None:
    """The stage named by the marker in ``path``, or None when there is no readable marker."""
    marker = Path(path) / MARKER
    try:
        stage = json.loads(marker.read_text()).get("stage")
    except (OSError, ValueError, AttributeError):
        return None
    return stage if isinstance(stage, str) else None


def has_content(path: str | Path) -> bool:
    """True when ``path`` exists and holds anything besides the marker."""
    path = Path(path)
    if not path.exists():
        return False
    if not path.is_dir():
        return True
    return any(p.name != MARKER for p in path.iterdir())


def check_removable(path: str | Path, stage: str, inputs: Iterable[str | Path] = ()) -> None:
    """Raise unless :func:`remove_output` may delete ``path`` (it does not delete anything)."""
    if Path(path).is_symlink():
        raise Wam4dError(f"{path}: refusing to delete it: it is a symbolic link; give the output "
                         "folder's own path")
    target = Path(path).resolve()
    if not target.exists():
        return
    for item in inputs:
        if not str(item):
            continue
        src = Path(item).resolve()
        if target == src or target in src.parents:
            raise Wam4dError(f"{path}: refusing to delete it: it is or contains "
                             f"{src}, an input of this `wam4d {stage}`; choose another output path")
    if not target.is_dir():
        raise Wam4dError(f"{path}: refusing to delete it: it is a file, not a "
                         f"`wam4d {stage}` output folder; choose another output path")
    if not has_content(target):
        return
    found = output_stage(target)
    if found == stage:
        return
    if found is not None:
        raise Wam4dError(f"{path}: refusing to delete it: it is the output of "
                         f"`wam4d {found}`, not of `wam4d {stage}`; choose another output path")
    raise Wam4dError(f"{path}: refusing to delete it: it has no {MARKER} naming it "
                     f"a `wam4d {stage}` output (it is another folder, or one written before wam4d "
                     "marked its outputs); choose another output path, or delete the folder "
                     "yourself if you are sure it is disposable")


def remove_output(path: str | Path, stage: str, inputs: Iterable[str | Path] = ()) -> None:
    """Delete the output folder ``path`` of ``wam4d <stage>`` after :func:`check_removable`.

    The folder is first renamed aside, so that an interruption leaves either the
    whole folder or none of it (the renamed leftover is deleted on the next call).
    """
    inputs = list(inputs)
    check_removable(path, stage, inputs)
    target = Path(path)
    trash = target.with_name(target.name + TRASH_SUFFIX)
    if trash.exists():
        shutil.rmtree(trash)
    if target.exists():
        os.replace(target, trash)
        shutil.rmtree(trash)
