"""The READMEs point at what exists: every relative link, and every path of the tree they name.

A path counts as the tree's when its first folder is one git tracks at the top level (so
``runs/default/cache`` and a dataset's ``meta/info.json`` are outputs, not the tree's); it is
looked up beside the README and at the root. Commands in fenced blocks are checked for the
scripts and files they run (``benchmarks/``, ``scripts/``, ``experiments/``, ``tests/``).
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\]\(([^)\s]+)\)")
INLINE = re.compile(r"`([^`\s]+)`")
FENCE = re.compile(r"^```.*?^```", re.S | re.M)
RUN_IN_FENCE = re.compile(r"(?<![\w./-])((?:benchmarks|scripts|experiments|tests)/[\w./-]+)")
PLACEHOLDER = re.compile(r"[<>*{}$…]|\.\.\.")


def _tracked() -> list[str]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True)
    return out.stdout.split()


TRACKED = _tracked()
TOP = {p.split("/", 1)[0] for p in TRACKED if "/" in p}
READMES = sorted(p for p in TRACKED if p.endswith("README.md") and (ROOT / p).is_file())


def _exists(readme: Path, target: str) -> bool:
    target = target.split("#", 1)[0].rstrip(".,;:")
    return any((base / target).exists() for base in (readme.parent, ROOT))


def broken_paths(readme: Path) -> list[str]:
    """The links and tree paths of ``readme`` that name nothing."""
    text = readme.read_text()
    bad = []
    for target in LINK.findall(text):
        if target.startswith(("http://", "https://", "mailto:", "#")):
            continue
        if not _exists(readme, target):
            bad.append(target)
    fences = FENCE.findall(text)
    prose = FENCE.sub("", text)
    names = [t for t in INLINE.findall(prose) if "/" in t and not t.startswith(("/", "--"))]
    names += [t for block in fences for t in RUN_IN_FENCE.findall(block)]
    for name in names:
        first = name.lstrip("./").split("/", 1)[0]
        if PLACEHOLDER.search(name) or "=" in name or first not in TOP | {".."}:
            continue
        if not _exists(readme, name):
            bad.append(name)
    return bad


def test_the_readmes_are_found():
    assert "README.md" in READMES and "train/README.md" in READMES and len(READMES) >= 8


@pytest.mark.parametrize("readme", READMES)
def test_every_path_a_readme_names_exists(readme):
    assert broken_paths(ROOT / readme) == [], f"{readme} names paths that do not exist"


def test_a_broken_path_is_found(tmp_path):
    doc = tmp_path / "README.md"
    doc.write_text("See [train](train/README.md), `envs/simulators.py`, `runs/default/cache`,\n"
                   "[gone](../nowhere/README.md), `train/no_such_module.py` and\n"
                   "```bash\npython benchmarks/bench_train.py\npython benchmarks/no_such_bench.py\n```\n")
    assert broken_paths(doc) == ["../nowhere/README.md", "train/no_such_module.py",
                                 "benchmarks/no_such_bench.py"]
