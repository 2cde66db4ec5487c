"""The package's layout cannot drift: imports go one way, bottom to top.

    base (errors, version, jsonable, files, lazy, arguments, studies)
      < model < study < analysis < report < top (cli, bench, progress, __init__)

A module may import its own layer and those below it, never one above; every
import counts, at module level or inside a function (a function-level import
only delays the dependency). The one listed exception is a result object's
``plot()``, which hands the result to :mod:`tolalloc.report.plots` at call time:
the figure code needs matplotlib and belongs with the report's other figures,
and ``result.plot()`` is the API that the README shows (pandas'
``DataFrame.plot`` works the same way).
"""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "tolalloc"

BASE = {"errors", "version", "jsonable", "files", "lazy", "arguments", "studies"}
RANKS = {"base": 0, "model": 1, "study": 2, "analysis": 3, "report": 4, "top": 5}

#: (importing module, function's qualified name, imported module): the allowed upward imports.
EXCEPTIONS = {
    ("tolalloc.analysis.results", "SimulationResult.plot", "tolalloc.report.plots"),
    ("tolalloc.analysis.ranking", "SobolResult.plot", "tolalloc.report.plots"),
}


def module_files() -> dict[str, Path]:
    """Every module of the package by dotted name, ``tolalloc.studies`` included."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    out["tolalloc.studies"] = ROOT / "studies" / "__init__.py"
    return out


MODULES = module_files()


def layer(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1:
        return "top"  # tolalloc/__init__.py, the lazy public API
    if parts[1] in RANKS and parts[1] not in ("base", "top"):
        return parts[1]
    if parts[1] in BASE:
        return "base"
    return "top"  # cli, bench, progress, __main__


class Imports(ast.NodeVisitor):
    """``(function qualname or "", imported module)`` for every import in a module."""

    def __init__(self, module: str, is_package: bool):
        self.module, self.is_package = module, is_package
        self.scope: list[str] = []
        self.found: list[tuple[str, str]] = []

    def _scoped(self, node):
        self.scope.append(node.name)
        self.generic_visit(node)
        self.scope.pop()

    visit_FunctionDef = visit_AsyncFunctionDef = visit_ClassDef = _scoped

    def visit_If(self, node):
        # `if TYPE_CHECKING:` imports never run; they count for the direction
        # (a type is a dependency too) but not as a module-level import cycle.
        test = node.test
        name = test.id if isinstance(test, ast.Name) else getattr(test, "attr", None)
        if name == "TYPE_CHECKING":
            self.scope.append("<TYPE_CHECKING>")
            self.generic_visit(node)
            self.scope.pop()
        else:
            self.generic_visit(node)

    def _add(self, target: str):
        if target == "tolalloc" or target.startswith("tolalloc."):
            self.found.append((".".join(self.scope), target))

    def visit_Import(self, node):
        for alias in node.names:
            self._add(alias.name)

    def visit_ImportFrom(self, node):
        base = node.module or ""
        if node.level:
            here = self.module.split(".")
            keep = len(here) - node.level + (1 if self.is_package else 0)
            base = ".".join(here[:keep] + ([base] if base else []))
        for alias in node.names:
            candidate = f"{base}.{alias.name}"
            # `from tolalloc.model import kernels` imports the module tolalloc.model.kernels
            self._add(candidate if candidate in MODULES else base)


def imports_of(module: str, source: str, is_package: bool = False) -> list[tuple[str, str]]:
    visitor = Imports(module, is_package)
    visitor.visit(ast.parse(source))
    return visitor.found


def violations(module: str, found) -> list[str]:
    """The imports of ``module`` that go upward and are not listed exceptions."""
    bad = []
    own = RANKS[layer(module)]
    for scope, target in found:
        if target == "tolalloc" and layer(module) != "top":
            bad.append(f"{module} ({scope or 'module level'}) imports the top-level package")
            continue
        if RANKS[layer(target)] > own and (module, scope, target) not in EXCEPTIONS:
            where = scope or "module level"
            bad.append(f"{module} ({where}) imports {target}: {layer(module)} -> {layer(target)}")
    return bad


@pytest.mark.parametrize("module", sorted(MODULES))
def test_every_module_imports(module):
    if module == "tolalloc.__main__":
        pytest.skip("running it runs the CLI")
    importlib.import_module(module)


def test_imports_go_one_way():
    bad = []
    for module, path in MODULES.items():
        found = imports_of(module, path.read_text(), path.name == "__init__.py")
        bad += violations(module, found)
    assert bad == [], "\n".join(bad)


def test_the_listed_exceptions_are_still_needed():
    """An exception that no import uses any more is removed from the list."""
    used = set()
    for module, path in MODULES.items():
        for scope, target in imports_of(module, path.read_text(), path.name == "__init__.py"):
            used.add((module, scope, target))
    assert EXCEPTIONS <= used, EXCEPTIONS - used


@pytest.mark.parametrize(
    "module, source",
    [
        ("tolalloc.model.chain", "from tolalloc.study.loader import Study\n"),
        ("tolalloc.model.chain", "def f():\n    from tolalloc.study import loader\n"),
        ("tolalloc.model.chain", "import tolalloc.analysis.stacks\n"),
        ("tolalloc.study.loader", "from tolalloc.analysis.sampling import space_for\n"),
        ("tolalloc.analysis.stacks", "from tolalloc.report import plots\n"),
        ("tolalloc.analysis.results", "def plot():\n    from tolalloc.report import html\n"),
        ("tolalloc.report.html", "from tolalloc.cli import app\n"),
        ("tolalloc.errors", "from tolalloc.model.chain import Chain\n"),
        ("tolalloc.analysis.stacks", "from tolalloc import simulate\n"),
        ("tolalloc.model.chain", "from ..study import loader\n"),
    ],
)
def test_the_check_catches_an_upward_import(module, source):
    assert violations(module, imports_of(module, source)) != []


@pytest.mark.parametrize(
    "module, source",
    [
        ("tolalloc.analysis.stacks", "from tolalloc.model.chain import Chain\n"),
        ("tolalloc.report.html", "from tolalloc.analysis import sampling\n"),
        ("tolalloc.study.loader", "from tolalloc.errors import StudyError\n"),
        ("tolalloc.cli", "from tolalloc.report.review import run_review\n"),
        ("tolalloc.model.error_model", "def f():\n    from tolalloc.model import kernels\n"),
    ],
)
def test_the_check_allows_a_downward_import(module, source):
    assert violations(module, imports_of(module, source)) == []


def test_type_checking_imports_count_for_the_direction_only():
    source = "if TYPE_CHECKING:\n    from tolalloc.report import plots\n"
    found = imports_of("tolalloc.analysis.stacks", source)
    assert found == [("<TYPE_CHECKING>", "tolalloc.report.plots")]
    assert violations("tolalloc.analysis.stacks", found) != []


def module_level_graph():
    graph = {}
    for module, path in MODULES.items():
        found = imports_of(module, path.read_text(), path.name == "__init__.py")
        graph[module] = {t for scope, t in found if not scope and t != module}
    return graph


def test_no_import_cycle_at_module_level():
    graph, state, cycles = module_level_graph(), {}, []

    def visit(node, trail):
        state[node] = "open"
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                cycles.append(trail[trail.index(nxt) :] + [nxt])
            elif nxt not in state:
                visit(nxt, trail + [nxt])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert cycles == [], cycles


def test_every_subpackage_says_what_it_holds_and_may_import():
    for name in ("model", "study", "analysis", "report"):
        package = importlib.import_module(f"tolalloc.{name}")
        doc = package.__doc__ or ""
        assert len(doc.split()) > 30 and "import" in doc, name
        assert sorted(package.__all__) == sorted(set(package.__all__)), name
        submodules = {p.stem for p in (PACKAGE / name).glob("*.py")}
        # A name equal to a submodule's would be replaced by the module once imported.
        assert not set(package.__all__) & submodules, name


def test_pyproject_lists_every_package():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    on_disk = {m for m, p in MODULES.items() if p.name == "__init__.py"}
    assert set(config["packages"]) == on_disk
    assert config["package-dir"]["tolalloc.studies"] == "studies"
    assert "py.typed" in config["package-data"]["tolalloc"] and (PACKAGE / "py.typed").exists()


def test_loading_a_study_stays_light():
    """`import tolalloc; load_study(...)` (every command's first step) loads no solver,
    kernels, plotting, Sobol or terminal libraries."""
    heavy = ("cvxpy", "numba", "matplotlib", "SALib", "rich", "typer", "jinja2", "dask")
    code = (
        "import sys, tolalloc\n"
        f"tolalloc.load_study({str(ROOT / 'studies' / 'line_scan_paper.toml')!r})\n"
        "import tolalloc.model, tolalloc.study, tolalloc.analysis, tolalloc.report\n"
        f"print(','.join(m for m in {heavy!r} if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
