"""The plan a results folder records, for rebuilding a report the current code would not redo alike.

A report is built from ``<results_dir>/data`` alone. When the code has moved on
since the runs were made (new configuration fields, another fingerprint), the
current plan no longer recognises the kept steps, and ``--report-only`` would
report nothing while a plain run would redo them all. :func:`kept_plan` reads
the plan back from the record instead: the steps and fingerprints of
``data/state.json``, the sections every run was made with from
``resolved.yaml``. It runs nothing (every step's action refuses).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import yaml

from wam4d.compare.plan import Experiment, Plan, Step, step_status
from wam4d.errors import Wam4dError

RUN_KINDS = ("train", "suite", "probe", "similarity", "videopred")


def _refuse(resume: bool, overwrite: bool) -> None:
    raise Wam4dError("a plan read back from a results folder's record runs nothing")


def kept_plan(exp: Experiment, stale: int) -> Plan:
    """The plan of the steps ``exp.results_dir`` records, with the sections they ran with;
    ``stale``: how many of them the current code would redo."""
    results = Path(exp.results_dir)
    state_path, resolved_path = results / "data" / "state.json", results / "resolved.yaml"
    if not state_path.exists() or not resolved_path.exists():
        raise Wam4dError(f"{results}: no record to rebuild from ({state_path.name} and "
                         f"{resolved_path.name} are both needed)")
    kept = json.loads(state_path.read_text()).get("steps", {})
    resolved = yaml.safe_load(resolved_path.read_text())
    steps, caches, runs = [], {}, []
    for key, rec in kept.items():
        kind, _, rest = key.partition("/")
        arm, seed, output = "", None, ""
        if kind in RUN_KINDS:
            arm, _, s = rest.partition("/")
            seed = int(s.lstrip("s"))
            if (arm, seed) not in runs:
                runs.append((arm, seed))
        elif kind == "extract":
            output = str(Path(resolved["work_dir"]) / "caches" / rest)
            caches[output] = key
        steps.append(Step(key, kind, rec["fingerprint"], "", _refuse,
                          section=(resolved.get("caches") or {}).get(rest) if kind == "extract" else None,
                          grow=rec.get("grow", {}), arm=arm, seed=seed, output=output))
    return Plan(exp, steps, str(resolved.get("dataset", "")), caches,
                str(resolved.get("reference_cache") or ""), runs, resolved.get("runs") or {},
                stale=stale)


def redo_count(plan: Plan, state: dict[str, Any]) -> int:
    """Steps recorded in ``state`` that ``plan`` (the current code's) would not take as done."""
    keys = {s.key for s in plan.steps if step_status(s, state) == "done"}
    return sum(k not in keys for k in state.get("steps", {}))


__all__ = ["kept_plan", "redo_count"]
