"""Every module of every package imports (catches syntax errors in modules no test touches)."""

import importlib
import pkgutil

import pytest

PACKAGES = ["recal.digit", "recal.safety", "recal.teachers", "recal.learning", "recal.evaluations"]


def _modules():
    for name in PACKAGES:
        pkg = importlib.import_module(name)
        yield name
        for info in pkgutil.iter_modules(pkg.__path__):
            yield f"{name}.{info.name}"


@pytest.mark.parametrize("module", sorted(_modules()))
def test_module_imports(module):
    importlib.import_module(module)
