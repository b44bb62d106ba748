"""notebooks/execute.py: the findings comparison and the marker extraction (no kernel started)."""

import importlib.util
import math
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "notebooks" / "execute.py"
_spec = importlib.util.spec_from_file_location("notebooks_execute", _PATH)
execute = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(execute)


def test_equal_findings_agree():
    a = {"x": 1.0, "v": [1, 2.5], "name": "dob", "ok": True, "none": None, "d": {"y": -3.0}}
    assert execute.compare(a, dict(a)) == []


def test_numbers_within_rtol_agree_and_beyond_differ():
    assert execute.compare({"x": 1.0}, {"x": 1.0 + 5e-7}) == []
    diffs = execute.compare({"x": 1.0}, {"x": 1.0 + 5e-6})
    assert len(diffs) == 1 and diffs[0].startswith("x:")
    assert execute.compare({"x": 1.0}, {"x": 1.0 + 5e-6}, rtol=1e-5) == []


def test_zero_needs_atol():
    assert execute.compare([0.0], [1e-20]) != []
    assert execute.compare([0.0], [1e-20], atol=1e-15) == []


def test_nan_equals_nan_and_int_float_compare_as_numbers():
    assert execute.compare([math.nan], [math.nan]) == []
    assert execute.compare([3], [3.0]) == []


def test_booleans_strings_and_structure_must_match():
    assert execute.compare({"ok": True}, {"ok": False}) == ["ok: True != False"]
    assert execute.compare({"ok": True}, {"ok": 1}) != []  # a bool is not the number 1
    assert execute.compare({"s": "dob"}, {"s": "adaptive"}) != []
    assert execute.compare({"v": [1, 2]}, {"v": [1, 2, 3]}) == ["v: length 2 != 3"]
    diffs = execute.compare({"a": 1, "b": 2}, {"a": 1, "c": 2})
    assert diffs == ["b: missing from the fresh run", "c: not in the committed outputs"]
    assert execute.compare({"d": {"e": [1.0, 2.0]}}, {"d": {"e": [1.0, 2.1]}}) == [
        "d.e[1]: 2.0 != 2.1"
    ]


def test_findings_of_takes_the_last_marker_line():
    nbformat = pytest.importorskip("nbformat")
    nb = nbformat.v4.new_notebook()
    first = nbformat.v4.new_code_cell("print(...)")
    first.outputs = [nbformat.v4.new_output("stream", name="stdout", text='FINDINGS {"a": 1}\n')]
    last = nbformat.v4.new_code_cell("print(...)")
    last.outputs = [
        nbformat.v4.new_output("stream", name="stderr", text='FINDINGS {"a": 3}\n'),
        nbformat.v4.new_output("stream", name="stdout", text='text\nFINDINGS {"a": 2}\nmore\n'),
    ]
    nb.cells = [nbformat.v4.new_markdown_cell("FINDINGS {}"), first, last]
    assert execute.findings_of(nb) == {"a": 2}
    nb.cells = [nbformat.v4.new_code_cell("1")]
    assert execute.findings_of(nb) is None


def test_every_committed_notebook_has_findings():
    nbformat = pytest.importorskip("nbformat")
    paths = execute.notebooks()
    assert [p.stem[:2] for p in paths] == ["01", "02", "03", "04", "05"]
    for p in paths:
        assert execute.findings_of(nbformat.read(p, as_version=4)) is not None, p.name
