"""The layering rules, checked on the source: ``fusion`` (the estimator) imports neither ``app``
nor ``ingest``, and ``ingest`` (network-server formats) does not import ``app``. Both stay usable
without the service (simulator, benchmarks, the payload formatter's tests) and cannot grow a cycle.

Imports are read with :mod:`ast`, so function-local and ``TYPE_CHECKING`` imports count too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FORBIDDEN = {
    "fusion": {"app", "ingest"},
    "ingest": {"app"},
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
