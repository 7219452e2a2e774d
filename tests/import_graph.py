"""The import graph of a source tree, read with ``ast``, and the checks of ``tests/test_layers.py``
(whose docstring states the rules)."""

from __future__ import annotations

import ast
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

LAZY = re.compile(r"(wam4d(?:\.\w+)+):\w+")
DOTTED = re.compile(r"wam4d(?:\.\w+)+")
WHERE = "list it in LAYERS in tests/test_layers.py and in package-dir and packages in pyproject.toml"


@dataclass
class Project:
    """The modules of a source tree, by dotted name, with their files and packages."""

    root: Path
    files: dict[str, Path]
    package: dict[str, str]          # module -> the installed package holding it
    folders: dict[str, Path]         # package -> its folder
    problems: list[str] = field(default_factory=list)  # unlisted package folders


def read_project(root: Path) -> Project:
    """Every module of the packages ``root``'s pyprojects install (their package-dir): the
    project's own, and those of distributions in its top-level folders (the LeRobot plugin)."""
    project = Project(root, {}, {}, {})
    for pyproject in [root / "pyproject.toml", *sorted(root.glob("*/pyproject.toml"))]:
        setuptools = tomllib.loads(pyproject.read_text())["tool"]["setuptools"]
        folders = {p: pyproject.parent / f for p, f in setuptools["package-dir"].items()}
        project.folders.update(folders)
        for package in sorted(set(setuptools.get("packages", folders)) ^ set(folders)):
            project.problems.append(f"package {package} is in only one of package-dir and "
                                    f"packages of {pyproject.relative_to(root)}: {WHERE}")
    for package, folder in project.folders.items():
        for path in sorted(folder.glob("*.py")):
            module = package if path.stem == "__init__" else f"{package}.{path.stem}"
            project.files[module], project.package[module] = path, package
    installed = {f.resolve() for f in project.folders.values()}
    found = [p.parent for p in root.glob("*/__init__.py")]
    found += [d for f in project.folders.values() for d in f.iterdir()
              if d.is_dir() and any(d.glob("*.py"))]
    for folder in sorted(set(found)):
        if folder.resolve() not in installed:
            project.problems.append(f"package folder {folder.relative_to(root)}/ is not installed: "
                                    f"{WHERE}")
    return project


def unknown_packages(project: Project, layers: dict[str, int]) -> list[str]:
    """Packages without a layer, and package folders that pyproject does not install."""
    unlisted = sorted(set(project.folders) - set(layers))
    return project.problems + [f"package {p} ({project.folders[p].name}/) has no layer: {WHERE}"
                               for p in unlisted]


def _bound(tree: ast.Module) -> set[str]:
    """Names a module binds at its top level ('*' when it may bind any: ``import *``,
    ``__getattr__``)."""
    out: set[str] = set()
    todo = list(tree.body)
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.add("*" if node.name == "__getattr__" else node.name)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            out.update(a.asname or a.name.split(".")[0] for a in node.names)
        elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            out.update(n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name))
        else:
            todo.extend(c for c in ast.iter_child_nodes(node) if isinstance(c, ast.stmt))
    return out


def _relative(module: str, is_package: bool, level: int, name: str) -> str:
    """The absolute name of a relative import of ``name`` at ``level`` inside ``module``."""
    parts = (module if is_package else module.rpartition(".")[0]).split(".")
    if level - 1 >= len(parts):
        return ""
    base = ".".join(parts[:len(parts) - level + 1])
    return f"{base}.{name}" if name else base


def _import_call(node: ast.Call, computed: bool = False) -> str | None:
    """The string literal ``importlib.import_module`` or ``__import__`` is called with (with
    ``computed``, "?" for a name computed at run time)."""
    func = node.func
    name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
    if name not in ("import_module", "__import__") or not node.args:
        return None
    arg = node.args[0]
    if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
        return arg.value
    return "?" if computed else None


def _loaded(tree: ast.Module) -> set[int]:
    """Ids of the import statements that run when the module loads (outside functions, classes'
    methods and ``if TYPE_CHECKING``)."""
    out: set[int] = set()
    todo: list[ast.AST] = list(tree.body)
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            out.add(id(node))
        elif isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            todo.extend(node.orelse)
        elif isinstance(node, (ast.If, ast.Try, ast.With, ast.ClassDef, ast.ExceptHandler)):
            todo.extend(c for c in ast.iter_child_nodes(node) if isinstance(c, (ast.stmt, ast.ExceptHandler)))
    return out


# How a module refers to another: an import that runs when it loads, one that runs later (in a
# function, or never: TYPE_CHECKING), a registry's "module:attr" string, a module's plain name
# (read only in a module that imports by a computed name; elsewhere it names a logger or a
# source to hash).
LOAD, LATER, REGISTRY, NAME = "load", "later", "registry", "name"


def references(module: str, tree: ast.Module, is_package: bool) -> list[tuple[str, int, str]]:
    """(dotted name, line, how) for everything ``module`` imports or names ("" for a relative
    import that climbs above the top package)."""
    out: list[tuple[str, int, str]] = []
    loaded = _loaded(tree)
    imports_by_name = any(isinstance(n, ast.Call) and _import_call(n, computed=True) for n in ast.walk(tree))
    for node in ast.walk(tree):
        line = getattr(node, "lineno", 0)
        how = LOAD if id(node) in loaded else LATER
        if isinstance(node, ast.Import):
            out += [(a.name, line, how) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = (node.module or "") if node.level == 0 else _relative(module, is_package, node.level,
                                                                         node.module or "")
            out += [(f"{base}.{a.name}" if base else "", line, how) for a in node.names]
        elif isinstance(node, ast.Call) and (text := _import_call(node)) is not None:
            dots = len(text) - len(text.lstrip("."))
            out.append((_relative(module, is_package, dots, text[dots:]) if dots else text, line, LATER))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            if match := LAZY.fullmatch(node.value):
                out.append((match.group(1), line, REGISTRY))
            elif imports_by_name and DOTTED.fullmatch(node.value):
                out.append((node.value, line, NAME))
    return out


@dataclass
class Graph:
    """Who refers to whom: ``edges[a][b]`` is the first line of ``a`` that imports or names
    ``b``; ``imports`` holds the import statements and calls only (for circles), ``loads`` the
    imports that run when a module loads, ``outside`` the other libraries each module loads."""

    edges: dict[str, dict[str, int]]
    imports: dict[str, dict[str, int]]
    loads: dict[str, dict[str, int]]
    outside: dict[str, dict[str, int]]
    unknown: list[str]

    def count(self) -> int:
        return sum(len(t) for t in self.edges.values())


def resolve(name: str, project: Project, bound: dict[str, set[str]]) -> str | None:
    """The module ``name`` refers to (``wam4d.analysis.ANALYSES`` -> ``wam4d.analysis``); None when no
    such module exists (an attribute of a package must be bound in its ``__init__``)."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        head = ".".join(parts[:i])
        if head in project.files:
            rest = parts[i:]
            if not rest or project.files[head].stem != "__init__":
                return head
            names = bound[head]
            return head if len(rest) == 1 and (rest[0] in names or "*" in names or rest[0] == "*") else None
    return None


def read_graph(project: Project) -> Graph:
    """The graph of every module's references to other modules of ``project``."""
    trees = {m: ast.parse(p.read_text(), str(p)) for m, p in project.files.items()}
    bound = {m: _bound(t) for m, t in trees.items()}
    graph = Graph(*({m: {} for m in project.files} for _ in range(4)), unknown=[])
    for module, path in project.files.items():
        for name, line, how in references(module, trees[module], path.stem == "__init__"):
            where = _where(project, module, line)
            if not name:
                graph.unknown.append(f"{where}: relative import beyond the top package")
            elif name.split(".")[0] != "wam4d":
                if how == LOAD:
                    graph.outside[module].setdefault(name, line)
            elif (target := resolve(name, project, bound)) is None:
                if how != NAME:  # a plain string may be a logger's name
                    graph.unknown.append(f"{where}: {name} is no module of the installed packages "
                                         f"(a new package? {WHERE})")
            elif target != module:
                graph.edges[module].setdefault(target, line)
                if how in (LOAD, LATER):
                    graph.imports[module].setdefault(target, line)
                if how == LOAD:
                    graph.loads[module].setdefault(target, line)
    return graph


def _where(project: Project, module: str, line: int) -> str:
    return f"{project.files[module].relative_to(project.root)}:{line}"


def upward(project: Project, graph: Graph, layers: dict[str, int]) -> list[str]:
    """Every reference that goes up, or across to another package of the same rank."""
    wrong = []
    for module, targets in graph.edges.items():
        mine = project.package[module]
        for target, line in targets.items():
            theirs = project.package[target]
            if theirs != mine and layers[theirs] >= layers[mine]:
                wrong.append(f"{_where(project, module, line)}: {module} -> {target}")
    return sorted(wrong)


def circles(imports: dict[str, dict[str, int]]) -> list[list[str]]:
    """The circles of a graph of imports, each as the path that closes it."""
    found: list[list[str]] = []
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(imports.get(node, ())):
            if state.get(nxt) == 1:
                found.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(imports):
        if node not in state:
            visit(node)
    return found


def check(root: Path, layers: dict[str, int]) -> list[str]:
    """Every problem of the tree at ``root``: unknown packages, unknown modules, references that
    go up a layer, circles of imports."""
    project = read_project(root)
    unknown = unknown_packages(project, layers)
    if unknown:
        return unknown
    graph = read_graph(project)
    return (graph.unknown + upward(project, graph, layers)
            + [" -> ".join(c) for c in circles(graph.imports)])


def heavy_at_start(project: Project, graph: Graph, heavy: tuple[str, ...], startup: tuple[str, ...]) -> list[str]:
    """Imports of ``heavy`` libraries that run when a start-up module loads (the core, every
    package's ``__init__``, ``startup``): in it, or in a module it loads."""
    todo = [m for m, p in project.files.items() if project.package[m] == "wam4d" or p.stem == "__init__"]
    todo += [m for m in startup if m in project.files]
    seen: set[str] = set()
    wrong = []
    while todo:
        module = todo.pop()
        if module in seen:
            continue
        seen.add(module)
        wrong += [f"{_where(project, module, line)}: {module} imports {name} when it loads"
                  for name, line in graph.outside[module].items() if name.split(".")[0] in heavy]
        todo += graph.loads[module]
    return sorted(wrong)
