"""The package's layers point one way, its modules form no circle, and start-up stays light.

Layers. Every module's imports are read with ``ast``: ``import`` statements
(top-level, function-local, ``TYPE_CHECKING``; relative ones resolved against
the module's package), string arguments of ``importlib.import_module`` and
``__import__``, the ``"module:attr"`` strings the registries and the CLI import
lazily and, in a module that imports by a computed name, every string that is
a module's dotted name (a table of modules to import). They are checked
against the layer order in ``LAYERS``: the core (``wam4d``) imports no stage; a
stage imports only the core and the stages before it; only the top layer
(``compare``, then ``cli``) names every stage. A package that ``LAYERS`` does
not list fails, as do a package folder that ``pyproject.toml`` does not install
and an import of a ``wam4d`` module that does not exist: a new package is
listed with its rank, never folded into the core.

Lazy imports. The heavy libraries (``HEAVY``: torch, mujoco, lerobot,
diffusers, metaworld, robosuite, open3d, pycolmap) are imported inside a
function only where start-up time needs it: in the modules the command line
loads before a stage runs (``--help``, config loading, input checks). Those are
the core (``wam4d/*``), every package's ``__init__`` (its registries) and what
``wam4d.cli.commands`` and ``wam4d.config`` load; none of them imports a heavy
library when it loads. Everywhere else a heavy import belongs at the top of the
module, where a reader sees it: the CLI reaches those modules through registry
strings and its command table, only when a stage runs.
"""

from __future__ import annotations

import functools
import subprocess
import sys
from pathlib import Path

from import_graph import (
    Graph,
    Project,
    check,
    circles,
    heavy_at_start,
    read_graph,
    read_project,
    unknown_packages,
    upward,
)

ROOT = Path(__file__).resolve().parents[1]

# Rank of every package; a module may import its own package or a lower rank only.
# Packages of equal rank (store and models, eval and bench) may not import each other: the
# networks (models) know nothing of the data on disk (store), and train and eval use both.
# The analyses read the eval stage's runs (its context, output folders and rollouts), so
# they sit above it.
LAYERS = {
    "wam4d": 0,
    "wam4d.store": 1,
    "wam4d.models": 1,
    "wam4d.envs": 2,
    "wam4d.collect": 3,
    "wam4d.extract": 4,
    "wam4d.train": 5,
    "wam4d.eval": 6,
    "wam4d.bench": 6,
    "wam4d.analysis": 7,
    "wam4d.compare": 8,
    "wam4d.cli": 9,
    "lerobot_policy_wam4d": 6,  # wam4d's policy for LeRobot: reads models, store and envs
}
HEAVY = ("torch", "mujoco", "lerobot", "diffusers", "metaworld", "robosuite", "open3d", "pycolmap")
STARTUP = ("wam4d.cli.commands", "wam4d.config")  # what the CLI loads before a stage runs


# -- the project ----------------------------------------------------------------------

def modules() -> dict[str, Path]:
    """Every module of the installed packages, by dotted name (other tests read them too)."""
    return read_project(ROOT).files


@functools.cache
def project_graph() -> tuple[Project, Graph]:
    project = read_project(ROOT)
    return project, read_graph(project)


def test_every_package_has_a_layer():
    problems = unknown_packages(read_project(ROOT), LAYERS)
    assert not problems, "\n".join(problems)


def test_the_graph_read_is_the_whole_project():
    """The checker read the project, not an empty tree: every layer has modules, and the modules
    reference each other."""
    project, graph = project_graph()
    assert len(project.files) >= 100 and graph.count() >= 350, (len(project.files), graph.count())
    assert set(project.package.values()) == set(LAYERS)
    assert not graph.unknown, "\n".join(graph.unknown)


def test_imports_point_down_the_layers():
    wrong = upward(*project_graph(), LAYERS)
    assert not wrong, "imports that go up (or across) a layer:\n" + "\n".join(wrong)


def test_no_import_circles():
    """No circle of imports. A registry's ``"module:attr"`` string is resolved at first use,
    after both modules are loaded, so a module may import the registry that names it (the
    string must still point down or within its layer: the test above)."""
    found = circles(project_graph()[1].imports)
    assert not found, "import circles:\n" + "\n".join(" -> ".join(c) for c in found)


def test_start_up_imports_no_heavy_library():
    wrong = heavy_at_start(*project_graph(), HEAVY, STARTUP)
    assert not wrong, "heavy imports on the start-up path:\n" + "\n".join(wrong)


def test_help_and_config_loading_leave_heavy_libraries_unloaded():
    """What the static check above promises, seen in a fresh interpreter."""
    code = ("import sys\nfrom wam4d.cli.commands import main\nfrom wam4d.config import load_pipeline\n"
            "load_pipeline('pipeline.yaml')\n"
            "for argv in (['--help'], ['train', '--help']):\n"
            "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
            f"print('loaded:', *(m for m in {HEAVY!r} if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.splitlines()[-1] == "loaded:", out.stdout.splitlines()[-1]


# -- the checker on small trees ---------------------------------------------------------

SMALL = {"wam4d": 0, "wam4d.store": 1, "wam4d.train": 2}


def tree(root: Path, files: dict[str, str], packages: dict[str, str] | None = None) -> Path:
    """A fake project at ``root``: ``packages`` (name -> folder) and ``files`` (path -> source)."""
    packages = packages or {"wam4d": "wam4d", "wam4d.store": "store", "wam4d.train": "train"}
    root.mkdir(parents=True, exist_ok=True)
    listed = ", ".join(f'"{p}" = "{f}"' for p, f in packages.items())
    (root / "pyproject.toml").write_text(f"[tool.setuptools]\npackage-dir = {{ {listed} }}\n"
                                         f"packages = {list(packages)!r}\n")
    for folder in packages.values():
        (root / folder).mkdir(exist_ok=True)
        (root / folder / "__init__.py").write_text("")
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return root


GOOD = {"wam4d/config.py": "X = 1\n",
        "store/cache.py": "from wam4d.config import X\nfrom . import shards\nfrom .shards import write\n",
        "store/shards.py": "import wam4d.config\ndef write():\n    pass\n",
        "train/model.py": "X = 1\n",
        "train/trainer.py": ("import importlib\nfrom ..store import cache\nfrom wam4d import config\n"
                             "T = {'x': 'wam4d.store.shards:write'}\n"
                             "def f():\n    return importlib.import_module('wam4d.store.cache')\n")}


def test_a_good_tree_passes(tmp_path):
    root = tree(tmp_path, GOOD)
    assert check(root, SMALL) == []
    graph = read_graph(read_project(root))
    assert graph.edges["wam4d.train.trainer"].keys() == {"wam4d.store.cache", "wam4d.store.shards",
                                                         "wam4d.config"}


UP = "wam4d.store.cache -> wam4d.train.model"


def test_an_upward_import_fails(tmp_path):
    root = tree(tmp_path, {**GOOD, "store/cache.py": "def f():\n    from wam4d.train.model import X\n"})
    assert check(root, SMALL) == [f"store/cache.py:2: {UP}"]


def test_a_relative_upward_import_fails(tmp_path):
    root = tree(tmp_path, {**GOOD, "store/cache.py": "from ..train import model\n"})
    assert check(root, SMALL) == [f"store/cache.py:1: {UP}"]
    root = tree(tmp_path, {**GOOD, "store/cache.py": "from ...x import y\n"})
    assert check(root, SMALL) == ["store/cache.py:1: relative import beyond the top package"]


def test_importlib_and_dunder_import_strings_count(tmp_path):
    for call in ("importlib.import_module('wam4d.train.model')", "__import__('wam4d.train.model')",
                 "import_module('..train.model', __package__)"):
        root = tree(tmp_path, {**GOOD, "store/cache.py": f"import importlib\ndef f():\n    {call}\n"})
        assert check(root, SMALL) == [f"store/cache.py:3: {UP}"], call
    # a table of modules imported by a computed name
    table = "import importlib\nM = {'a': 'wam4d.train.model'}\ndef f(k):\n    importlib.import_module(M[k])\n"
    root = tree(tmp_path, {**GOOD, "store/cache.py": table})
    assert check(root, SMALL) == [f"store/cache.py:2: {UP}"]
    # elsewhere a module's name is only a name (a logger's, a source to hash)
    root = tree(tmp_path, {**GOOD, "store/cache.py": "LOG = 'wam4d.train.model'\n"})
    assert check(root, SMALL) == []


def test_a_registry_string_counts(tmp_path):
    root = tree(tmp_path, {**GOOD, "store/cache.py": "T = {'k': 'wam4d.train.model:X'}\n"})
    assert check(root, SMALL) == [f"store/cache.py:1: {UP}"]


def test_a_package_without_a_layer_fails(tmp_path):
    packages = {"wam4d": "wam4d", "wam4d.store": "store", "wam4d.train": "train", "wam4d.models": "models"}
    root = tree(tmp_path, {**GOOD, "models/net.py": "from wam4d.train import model\n"}, packages)
    problems = check(root, SMALL)
    assert len(problems) == 1 and "package wam4d.models (models/) has no layer" in problems[0]
    assert "LAYERS in tests/test_layers.py" in problems[0]


def test_a_package_folder_pyproject_does_not_install_fails(tmp_path):
    for rel in ("models/__init__.py", "train/models/net.py"):
        root = tree(tmp_path / rel.replace("/", "_"), {**GOOD, rel: "import torch\n"})
        problems = check(root, SMALL)
        folder = rel.rpartition("/")[0]
        assert len(problems) == 1 and f"package folder {folder}/ is not installed" in problems[0], problems


def test_an_import_of_a_module_that_does_not_exist_fails(tmp_path):
    for text in ("import wam4d.models.net\n", "from wam4d.models import net\n", "from wam4d import models\n",
                 "T = {'k': 'wam4d.models.net:Net'}\n"):
        root = tree(tmp_path, {**GOOD, "train/trainer.py": text})
        problems = check(root, SMALL)
        assert len(problems) == 1 and "wam4d.models" in problems[0] and "no module" in problems[0], text


def test_a_circle_fails(tmp_path):
    root = tree(tmp_path, {**GOOD, "wam4d/config.py": "def f():\n    import wam4d.errors\n",
                           "wam4d/errors.py": "from wam4d.config import f\n"})
    assert check(root, SMALL) == ["wam4d.config -> wam4d.errors -> wam4d.config"]
    # a registry string naming its importer closes no circle (it is resolved at first use)
    root = tree(tmp_path, {**GOOD, "wam4d/config.py": "T = {'k': 'wam4d.errors:E'}\n",
                           "wam4d/errors.py": "from wam4d.config import T\n"})
    assert check(root, SMALL) == []


def test_a_heavy_import_on_the_start_up_path_fails(tmp_path):
    root = tree(tmp_path, {**GOOD, "store/__init__.py": "from wam4d.store.shards import write\n",
                           "store/shards.py": "import torch\ndef write():\n    pass\n",
                           "train/trainer.py": "import torch\n"})
    project = read_project(root)
    assert heavy_at_start(project, read_graph(project), HEAVY, STARTUP) == [
        "store/shards.py:1: wam4d.store.shards imports torch when it loads"]
