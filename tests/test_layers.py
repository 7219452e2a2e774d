"""The package's layers point one way and its modules form no circle.

Every module's imports are read with ``ast`` -- top-level, function-local and
``TYPE_CHECKING`` ones, and the ``"module:attr"`` strings the registries and
the CLI import lazily -- and checked against the layer order: the core
(``wam4d``) imports no stage; a stage imports only the core and the stages
before it; only the top layer (``compare``, then ``cli``) names every stage.
"""

from __future__ import annotations

import ast
import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Rank of every package; a module may import its own package or a lower rank only.
# Packages of equal rank (eval and bench) may not import each other.
LAYERS = {
    "wam4d": 0,
    "wam4d.store": 1,
    "wam4d.envs": 2,
    "wam4d.collect": 3,
    "wam4d.extract": 4,
    "wam4d.train": 5,
    "wam4d.eval": 6,
    "wam4d.bench": 6,
    "wam4d.compare": 7,
    "wam4d.cli": 8,
}
LAZY = re.compile(r"(wam4d(?:\.\w+)+):\w+")


def modules() -> dict[str, Path]:
    """Every module of the installed packages, by dotted name, from pyproject's package-dir."""
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    out = {}
    for package, folder in setuptools["package-dir"].items():
        for path in sorted((ROOT / folder).glob("*.py")):
            out[package if path.stem == "__init__" else f"{package}.{path.stem}"] = path
    return out


def resolve(name: str, known: dict[str, Path]) -> str:
    """The module ``name`` refers to (``wam4d.eval.X`` where X is an attribute -> ``wam4d.eval``)."""
    while name not in known and "." in name:
        name = name.rsplit(".", 1)[0]
    return name if name in known else ""


def imports_of(path: Path, known: dict[str, Path], lazy: bool = True) -> set[str]:
    """The modules ``path`` imports (every ``import`` statement); with ``lazy`` also the ones
    its ``"module:attr"`` strings name."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [f"{node.module}.{a.name}" for a in node.names]
        elif lazy and isinstance(node, ast.Constant) and isinstance(node.value, str):
            match = LAZY.fullmatch(node.value)
            names = [match.group(1)] if match else []
        out.update(r for n in names if n.startswith("wam4d") and (r := resolve(n, known)))
    return out


def package_of(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2]) if ".".join(parts[:2]) in LAYERS else "wam4d"


def graph(lazy: bool = True) -> dict[str, set[str]]:
    known = modules()
    return {m: imports_of(p, known, lazy) - {m} for m, p in known.items()}


def test_every_package_has_a_layer():
    packages = {package_of(m) for m in modules()}
    assert packages == set(LAYERS), f"packages without a layer: {packages - set(LAYERS)}"


def test_imports_point_down_the_layers():
    wrong = []
    for module, targets in graph().items():
        mine = package_of(module)
        for target in targets:
            theirs = package_of(target)
            if theirs != mine and LAYERS[theirs] >= LAYERS[mine]:
                wrong.append(f"{module} -> {target}")
    assert not wrong, "imports that go up (or across) a layer:\n" + "\n".join(sorted(wrong))


def test_no_import_circles():
    """No circle of import statements. A registry's ``"module:attr"`` string is resolved at first
    use, after both modules are loaded, so a module may import the registry that names it (the
    string must still point down or within its layer: the test above)."""
    g = graph(lazy=False)
    cycles: list[list[str]] = []
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(g.get(node, ())):
            if state.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(g):
        if node not in state:
            visit(node)
    assert not cycles, "import circles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_the_checker_sees_local_imports_and_lazy_strings(tmp_path):
    """The reader is not blind: a function-local import and a registry string both count."""
    known = {"wam4d.a": tmp_path / "a.py", "wam4d.b": tmp_path / "b.py", "wam4d.c": tmp_path / "c.py"}
    (tmp_path / "a.py").write_text("def f():\n    from wam4d.b import x\nT = {'k': 'wam4d.c:Thing'}\n")
    assert imports_of(tmp_path / "a.py", known) == {"wam4d.b", "wam4d.c"}
