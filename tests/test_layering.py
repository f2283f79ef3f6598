"""The layering rules, checked on the source: ``fusion`` (the estimator) imports neither ``app``
nor ``ingest``, and ``ingest`` (network-server formats) does not import ``app``. Both stay usable
without the service (simulator, benchmarks, the payload formatter's tests) and cannot grow a cycle.

Inside ``app`` the data flows one way (docs/architecture.md): ``common`` and ``db`` import nothing
above them; ``pipeline``, ``alerts`` and ``tracks`` (inside the ingest's transaction, or reading what
it stored) never import the HTTP API, the receivers, the after-commit side or the command line;
``notify`` never imports the receivers, the API or the command line; and no module of ``app``
reaches itself again through its imports.

Imports are read with :mod:`ast`, so function-local and ``TYPE_CHECKING`` imports count too.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FORBIDDEN = {
    "fusion": {"app", "ingest"},
    "ingest": {"app"},
}

# Inside app: the subpackages each one may not import (app.settings is importable by all).
_ABOVE_THE_TRANSACTION = {"api", "receive", "notify", "cli"}
_APP_SUBPACKAGES = {
    "common", "db", "pipeline", "alerts", "tracks", "notify", "evacuations", "access", "api", "receive", "cli",
}
APP_FORBIDDEN = {
    "common": _APP_SUBPACKAGES - {"common"},
    "db": _APP_SUBPACKAGES - {"db", "common"},
    "pipeline": _ABOVE_THE_TRANSACTION,
    "alerts": _ABOVE_THE_TRANSACTION,
    "tracks": _ABOVE_THE_TRANSACTION,
    "notify": {"receive", "api", "cli", "evacuations"},
    # The muster watch runs beside the API (after commit, like notify) and streams through notify.
    "evacuations": {"receive", "api", "cli"},
}


def imported_packages(source: str, module: str) -> set[str]:
    """Top-level package names that ``source`` (of dotted ``module``) imports, relative imports
    resolved against ``module``."""
    packages: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            packages.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")[: -node.level]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target:
                packages.add(target.split(".")[0])
    return packages


def _modules(package: str) -> list[tuple[str, Path]]:
    return [
        (".".join(path.relative_to(ROOT).with_suffix("").parts), path)
        for path in sorted((ROOT / package).rglob("*.py"))
    ]


def test_the_checker_sees_every_kind_of_import() -> None:
    source = (
        "import app.api.app\n"
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from ingest.messages import NetworkUplink\n"
        "def f():\n    from .. import app_helper\n"
        "from . import sibling\n"
    )
    assert imported_packages(source, "fusion.sub.module") == {"app", "typing", "ingest", "fusion"}
    assert "app" not in imported_packages("import application\nimport apps.x\n", "fusion.ekf")


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_layering(package: str) -> None:
    modules = _modules(package)
    assert modules, f"no modules found under {package}/"
    violations = [
        f"{path.relative_to(ROOT)} imports {name}"
        for module, path in modules
        for name in sorted(imported_packages(path.read_text(encoding="utf-8"), module) & FORBIDDEN[package])
    ]
    assert violations == []


def imported_modules(source: str, module: str, known: set[str]) -> set[str]:
    """The modules of ``known`` that ``source`` (of dotted ``module``) imports, wherever the import
    stands: ``from package import name`` counts as importing ``package.name`` when that is a module,
    and otherwise as importing ``package``."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names if alias.name in known)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                package = module.split(".")[: -node.level]
                base = ".".join(package + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            for alias in node.names:
                if f"{base}.{alias.name}" in known:
                    found.add(f"{base}.{alias.name}")
                elif base in known:
                    found.add(base)
    return found - {module}


def _app_graph() -> dict[str, set[str]]:
    modules = {
        name.removesuffix(".__init__"): path for name, path in _modules("app")
    }
    known = set(modules)
    return {
        name: imported_modules(path.read_text(encoding="utf-8"), name, known) for name, path in modules.items()
    }


def _cycles(graph: dict[str, set[str]]) -> Iterator[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()

    def visit(node: str) -> Iterator[list[str]]:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in sorted(graph.get(node, ())):
            if target not in index:
                yield from visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component: list[str] = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                yield sorted(component)

    for node in sorted(graph):
        if node not in index:
            yield from visit(node)


def test_the_module_graph_sees_function_level_imports_and_finds_cycles() -> None:
    known = {"app.a", "app.b", "app.b.c"}
    source = "def f():\n    from app.b import c\n    from app import b\n"
    assert imported_modules(source, "app.a", known) == {"app.b.c", "app.b"}
    assert list(_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}})) == [["a", "b", "c"]]
    assert list(_cycles({"a": {"b"}, "b": set()})) == []


@pytest.mark.parametrize("package", sorted(APP_FORBIDDEN))
def test_app_layering(package: str) -> None:
    graph = _app_graph()
    members = [name for name in graph if name.split(".")[1:2] == [package]]
    assert members, f"no modules found under app/{package}/"
    violations = [
        f"{name} imports {target}"
        for name in sorted(members)
        for target in sorted(graph[name])
        if target.split(".")[1:2] and target.split(".")[1] in APP_FORBIDDEN[package]
    ]
    assert violations == []


def test_no_import_cycle_between_the_modules_of_app() -> None:
    assert list(_cycles(_app_graph())) == []


def test_every_package_of_app_has_a_place_in_the_rules() -> None:
    """A new package of ``app`` must be placed in the layering (``_APP_SUBPACKAGES``), so that no
    package slips past the rules above by being unnamed."""
    packages = {path.parent.name for path in (ROOT / "app").glob("*/__init__.py")}
    assert packages - {"static"} == _APP_SUBPACKAGES
