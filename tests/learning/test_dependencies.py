"""learning/ depends on recal.digit only (DESIGN.md section 2): never teachers, safety, evaluations."""

import ast
import pathlib

import recal.learning

FORBIDDEN = ("recal.teachers", "recal.safety", "recal.evaluations")


def test_learning_imports_neither_teachers_nor_safety_nor_evaluations():
    root = pathlib.Path(recal.learning.__file__).parent
    for path in root.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                assert not name.startswith(FORBIDDEN), f"{path.name} imports {name}"
