"""Dependencies point one way (DESIGN.md section 2): each package imports only what it may."""

import ast
import importlib
import pathlib

import pytest

FORBIDDEN = {
    "recal.safety": ("recal.digit", "recal.teachers", "recal.learning", "recal.evaluations"),
    "recal.digit": ("recal.teachers", "recal.learning", "recal.evaluations"),
    "recal.teachers": ("recal.learning", "recal.evaluations"),
    "recal.learning": ("recal.teachers", "recal.safety", "recal.evaluations"),
}


def _imports(path: pathlib.Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_only_what_the_design_allows(package):
    root = pathlib.Path(importlib.import_module(package).__file__).parent
    for path in root.glob("*.py"):
        for name in _imports(path):
            assert not name.startswith(FORBIDDEN[package]), f"{package}: {path.name} imports {name}"
