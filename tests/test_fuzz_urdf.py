"""A property-based test of the URDF reader on hostile input (issue 35's URDF classes).

Hypothesis mutates tests/data/gripper_arm.urdf (a published-style file: fixed frames on both
sides, a gripper with a mimic joint, a transmission) and the ``plant`` options beside it:
numbers replaced by non-finite, overflowing, huge, tiny, negative or malformed ones, elements
dropped or duplicated, names changed (two joints or links with one name, a joint naming no
link), joint types changed, the file cut short, and the options' joints, locks, tool, payload
and gravity mutated. Each case builds the plant as a config does (``tuning.plants.get``). The
contract:

* a valid plant: a finite chain whose nominal mass matrix at the start is positive definite
  (``PlantSpec.inertia`` > 0), its defaults finite; or
* a :class:`tuning.errors.UserError` whose message is one line;
* nothing else: any other exception (a bug) fails with its traceback, and a case past
  :data:`HANG_S` seconds of CPU time counts as a hang.

The fast profile (:data:`FAST_EXAMPLES`, derandomised) is in the everyday subset; the long one
runs on demand, as tests/test_fuzz.py's::

    DOBJAX_FUZZ_EXAMPLES=1000 .venv/bin/python -m pytest tests/test_fuzz_urdf.py -m fuzz_long \\
        -p no:xdist -o addopts="" -q -s

and prints its counts per outcome. Each class of refusal keeps a regression test in
tests/test_urdf_tree.py.
"""

from __future__ import annotations

import math
import os
import re
import signal
import sys
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from tuning import plants  # noqa: E402
from tuning.errors import UserError  # noqa: E402

FAST_EXAMPLES = 12
HANG_S = 60
SOURCE = (Path(__file__).resolve().parent / "data" / "gripper_arm.urdf").read_text()
KEPT = ["j1", "j2", "j3"]

NUMBERS = ["nan", "inf", "-inf", "1e999", "-1e999", "1e300", "1e9", "1e10", "-1", "0", "1e-300",
           "abc", "", "1 2", "0x10", "1e308 1e308 1e308", "0 0 0", "1e200 1e200 0", "-0.0",
           "3", "0.5"]  # fmt: skip
TYPES = ["fixed", "revolute", "continuous", "prismatic", "floating", "planar", "bogus", ""]
ATTRIBUTE = re.compile(r'(\w+)="([^"]*)"')
_EMPTY = r"<(link|joint|inertial|mass|inertia|axis|limit|mimic|origin|dynamics)\b[^>]*/>"
ELEMENT = re.compile(_EMPTY + r"|<(link|joint)\b[^>]*>.*?</\2>", re.S)


def _spans(pattern, text):
    return [m.span() for m in pattern.finditer(text)]


@st.composite
def robots(draw):
    """``(text, plant options)``: the source with a few mutations."""
    text = SOURCE
    for _ in range(draw(st.integers(0, 3))):
        kind = draw(st.sampled_from(["number"] * 4 + ["drop", "dup", "name", "type", "cut"]))
        numbers = [m for m in ATTRIBUTE.finditer(text) if m.group(1) not in ("name", "link")]
        names = [m for m in ATTRIBUTE.finditer(text) if m.group(1) in ("name", "link", "joint")]
        types = [m for m in ATTRIBUTE.finditer(text) if m.group(1) == "type"]
        elements = _spans(ELEMENT, text)
        pool = {"number": numbers, "name": names, "type": types, "drop": elements}
        if not {**pool, "dup": elements}.get(kind, [text]):
            continue  # nothing of that kind left in a file cut short
        if kind == "number":
            m = draw(st.sampled_from(numbers))
            value = draw(st.sampled_from(NUMBERS))
            text = text[: m.start(2)] + value + text[m.end(2) :]
        elif kind in ("drop", "dup"):
            a, b = draw(st.sampled_from(elements))
            text = text[:a] + (text[a:b] * 2 if kind == "dup" else "") + text[b:]
        elif kind == "name":
            m = draw(st.sampled_from(names))
            value = draw(st.sampled_from(["j1", "j2", "link1", "link3", "hand", "nowhere", ""]))
            text = text[: m.start(2)] + value + text[m.end(2) :]
        elif kind == "type":
            m = draw(st.sampled_from(types))
            text = text[: m.start(2)] + draw(st.sampled_from(TYPES)) + text[m.end(2) :]
        else:
            text = text[: draw(st.integers(0, len(text)))]
    opts = {"joints": KEPT, "lock": {"finger_joint1": 0.02}}
    for _ in range(draw(st.integers(0, 2))):
        key = draw(st.sampled_from(["joints", "lock", "tool", "payload", "gravity", "sha256"]))
        opts[key] = draw(
            {
                "joints": st.one_of(st.none(), st.just([]), st.lists(st.sampled_from(
                    ["j1", "j2", "j3", "finger_joint1", "finger_joint2", "camera_joint", "x"]),
                    max_size=4)),
                "lock": st.dictionaries(
                    st.sampled_from(["finger_joint1", "finger_joint2", "j2", "tool0_joint", "x"]),
                    st.sampled_from([0.0, 0.01, 0.04, 0.05, -1.0, 1e300, math.nan, "a"]),
                    max_size=2),
                "tool": st.sampled_from(["tool0", "hand", "camera", "base", "world", "x", "", 3]),
                "payload": st.sampled_from([[0, 1], [1, 0], [-1, 1], 2.0, [0, math.inf],
                                            {"mass": [0, 1], "com": [0, 0, 0.1]},
                                            {"mass": [0, 1], "com": [0]}, {"com": [0, 0, 0]}, "a"]),
                "gravity": st.sampled_from([[0, 0, -9.81], [0, 0, 9.81], [0, 0], [0, 0, math.nan],
                                            [1e300, 0, 0], "down"]),
                "sha256": st.sampled_from(["0" * 64, "abc", None, 7]),
            }[key]
        )  # fmt: skip
    return text, opts


COUNTS: Counter = Counter()


class Hang(BaseException):
    pass


def check_contract(text: str, opts: dict) -> str:
    with tempfile.TemporaryDirectory(prefix="dobjax-fuzz-urdf-") as tmp:
        path = Path(tmp) / "robot.urdf"
        path.write_text(text)

        def on_alarm(signum, frame):
            raise Hang(f"{opts} ran past {HANG_S} s")

        previous = signal.signal(signal.SIGPROF, on_alarm)
        signal.setitimer(signal.ITIMER_PROF, HANG_S)
        try:
            spec = plants.get({"urdf": str(path), **opts})
        except UserError as e:
            message = str(e)
            assert message and "\n" not in message, message
            assert "Traceback" not in message
            return "refused"
        except Hang:
            COUNTS["hang"] += 1
            raise
        finally:
            signal.setitimer(signal.ITIMER_PROF, 0)
            signal.signal(signal.SIGPROF, previous)
    chain = spec.plant
    assert chain.dof >= 1
    assert all(math.isfinite(v) and v > 0 for v in spec.inertia), spec.inertia
    assert all(math.isfinite(float(v)) for v in spec.nominal)
    sc = spec.scenario()
    assert np.all(np.isfinite(np.asarray(sc.disturbance.amplitude)))
    assert spec.input_limit is None or all(v > 0 for v in spec.input_limit)
    return "valid"


def _run(case):
    outcome = check_contract(*case)
    COUNTS[outcome] += 1
    COUNTS["examples"] += 1


COMMON = {"deadline": None, "database": None, "print_blob": True,
          "suppress_health_check": list(HealthCheck)}  # fmt: skip


@settings(max_examples=FAST_EXAMPLES, derandomize=True, **COMMON)
@given(robots())
def test_fuzz_urdf_fast(case):
    _run(case)


LONG = int(os.environ.get("DOBJAX_FUZZ_EXAMPLES", "0") or 0)


@pytest.mark.fuzz_long
@pytest.mark.skipif(LONG <= 0, reason="the long fuzz profile: set DOBJAX_FUZZ_EXAMPLES=1000")
@settings(max_examples=max(LONG, 1), **COMMON)
@given(robots())
def test_fuzz_urdf_long(case):
    _run(case)


@pytest.fixture(scope="module", autouse=True)
def report():
    yield
    if COUNTS:
        print(f"\nfuzz counts: {dict(sorted(COUNTS.items()))}", file=sys.__stderr__)
