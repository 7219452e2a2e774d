"""The declared version of each stage's code: part of every result's identity.

A result (a dataset, cache, checkpoint, evaluation, a ``wam4d run`` stage, a
``wam4d compare`` step) depends on its configuration and on the code that made
it. Configuration enters fingerprints field by field (:mod:`wam4d.fingerprint`);
code enters as the number below. Bump a stage's number when a change to its code
can change its results (a loss, a teacher, the rollout loop), not for a comment
or a refactor that keeps every number: results made by the old number then no
longer count as up to date, and a report that holds both says so.

Why a declared number rather than the git commit or a hash of the sources: a
commit or hash changes with every edit, so a docstring fix would re-run a
ten-hour study, and an installed copy has no git history. The number is kept
honest by ``tests/test_code_version.py``: it hashes each stage's code (its
syntax tree, without docstrings) and fails when the code changed since the
hash recorded for the stage's current number, until the change is recorded
(``python scripts/stage_versions.py --record``) -- bumping the number first when
results can change.

A version of 1 stays out of fingerprints (every result recorded before the
versions existed was made at 1), so old results keep their identities.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
from pathlib import Path
from typing import Any

CODE_VERSIONS: dict[str, int] = {
    "collect": 1,
    "extract": 1,
    "train": 1,
    "eval": 1,
    "bench": 1,
}

# The packages whose code makes each stage's results (lower layers are covered by their own
# stage's number through the upstream fingerprints). The networks (``wam4d.models``) are the
# train stage's: a checkpoint is made by them and carries train's number to its evaluations.
# The analyses (probes, similarity, video prediction) are results of ``wam4d eval``, made at
# eval's number.
SOURCES: dict[str, tuple[str, ...]] = {
    "collect": ("wam4d.collect", "wam4d.envs"),
    "extract": ("wam4d.extract", "wam4d.store"),
    "train": ("wam4d.models", "wam4d.train"),
    "eval": ("wam4d.eval", "wam4d.analysis", "wam4d.envs"),
    "bench": ("wam4d.bench",),
}


def version(stage: str) -> int:
    if stage not in CODE_VERSIONS:
        raise KeyError(f"no code version for stage {stage!r}; known: {', '.join(CODE_VERSIONS)}")
    return CODE_VERSIONS[stage]


def code_identity(*stages: str) -> dict[str, Any]:
    """What enters a fingerprint for the code of ``stages``: nothing while all are at 1."""
    bumped = {s: version(s) for s in stages if version(s) != 1}
    return {"code": bumped} if bumped else {}


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
                and body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return tree


def _package_files(package: str) -> list[Path]:
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError(f"package {package} not found")
    return sorted(p for folder in spec.submodule_search_locations for p in Path(folder).glob("*.py"))


def source_hash(stage: str) -> str:
    """sha256 (16 hex digits) of the code of ``stage``'s packages: each module's syntax tree
    without docstrings, so comments, docstrings and formatting do not count."""
    h = hashlib.sha256()
    for package in SOURCES[stage]:
        for path in _package_files(package):
            tree = _strip_docstrings(ast.parse(path.read_text(), str(path)))
            h.update(f"{package}.{path.stem}\n{ast.dump(tree)}\n".encode())
    return h.hexdigest()[:16]
