"""digit/ depends on recal.safety only (DESIGN.md section 2): never teachers, learning, evaluations."""

import ast
import pathlib

import recal.digit

FORBIDDEN = ("recal.teachers", "recal.learning", "recal.evaluations")


def test_digit_imports_neither_teachers_nor_learning_nor_evaluations():
    root = pathlib.Path(recal.digit.__file__).parent
    for path in root.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                assert not name.startswith(FORBIDDEN), f"{path.name} imports {name}"
