"""The suite's marks sit on the tests themselves, never in a list of names in ``conftest.py``.

A list of test or file names in ``conftest.py`` loses its mark silently when a test is renamed.
``conftest.py`` therefore defines no collection hook and holds no string that names a test
function or a test file of this folder.
"""

import ast
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _test_names():
    names = set()
    for path in HERE.glob("test_*.py"):
        names.add(path.name)
        names.add(path.stem)
        for node in ast.walk(ast.parse(path.read_text())):
            kinds = (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)
            if isinstance(node, kinds) and node.name.startswith(("test_", "Test")):
                names.add(node.name)
    return names


def test_conftest_names_no_test_and_no_test_file():
    tree = ast.parse((HERE / "conftest.py").read_text())
    hooks = {
        node.name
        for node in ast.walk(tree)
        if isinstance(node, ast.FunctionDef) and node.name == "pytest_collection_modifyitems"
    }
    assert not hooks, "mark tests with pytestmark or decorators, not in conftest.py"
    strings = {
        node.value
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant) and isinstance(node.value, str)
    }
    named = sorted(strings & _test_names())
    assert not named, f"conftest.py names tests or test files: {named}"


def test_the_guard_sees_the_names_it_looks_for():
    names = _test_names()
    assert "test_markers.py" in names
    assert "test_conftest_names_no_test_and_no_test_file" in names
