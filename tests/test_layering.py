"""Imports run downward only: the domain (``roboeye/``) knows no service, offline job, command or
benchmark, the services know no offline job or command, and the offline jobs (``indexer/``) know no
service or command. Read from the source (ast), so an import inside a function counts too."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FORBIDDEN = {  # package -> the top-level packages none of its modules may import
    "roboeye": {"services", "indexer", "roboeye_cli", "bench"},
    "services": {"indexer", "roboeye_cli", "bench"},
    "indexer": {"services", "roboeye_cli", "bench"},
}


def imported_packages(source: str, filename: str) -> list[tuple[int, str]]:
    """(line, top-level package) of every absolute import in ``source``."""
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name.split(".")[0]) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module.split(".")[0]))
    return found


def upward_imports(package: str) -> list[str]:
    """``path:line imports X`` for each import of ``package``'s modules that runs upward."""
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for line, imported in imported_packages(path.read_text(), str(path)):
            if imported in FORBIDDEN[package]:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {imported}")
    return bad


def test_the_walker_sees_every_kind_of_import() -> None:
    lines = ["import services.x", "from indexer import build", "def f():", "    from bench.common import y"]
    source = "\n".join([*lines, "from . import z"])
    assert imported_packages(source, "<test>") == [(1, "services"), (2, "indexer"), (4, "bench")]


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_no_upward_import(package: str) -> None:
    assert list((ROOT / package).rglob("*.py")), f"no modules found under {package}/"
    assert upward_imports(package) == []
