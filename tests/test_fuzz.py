"""A property-based test of the command line's contract on hostile input.

Hypothesis generates configs (mutations of the defaults: wrong types, whole floats, huge, tiny,
negative and non-finite numbers, unknown keys, deep nesting, a non-object top level), gain-set
files (mutated variables, controller, format) and argument lists of ``tune``, ``evaluate``
and ``reproduce``, and runs ``tuning.cli.main`` in-process in a fresh folder. The contract:

* exit 0, every JSON file written is standard JSON (``NaN`` / ``Infinity`` refused), no
  temporary file is left, and no warning was issued; or
* exit 2 with exactly one line on stderr, no traceback, and no new file or folder;
* nothing else: any other exception (a bug) fails the test with its traceback, and a run past
  :data:`HANG_S` seconds of CPU time (the process's, every thread) counts as a hang.

Most generated inputs are refused by validation in milliseconds; the runs that pass it are kept
tiny (horizon 0.02 s or less, batches and budgets of 1 or 2) unless a mutation changes a size,
so they take seconds. The fast profile (:data:`FAST_EXAMPLES` examples, derandomised) runs in
the default test run; the long one runs on demand::

    DOBJAX_FUZZ_EXAMPLES=1000 .venv/bin/python -m pytest tests/test_fuzz.py -m fuzz_long \\
        -p no:xdist -o addopts="" -q -s

and prints (and with ``DOBJAX_FUZZ_REPORT=FILE`` writes) its counts per outcome.
"""

import contextlib
import io as _io
import json
import math
import os
import signal
import sys
import tempfile
import warnings
from collections import Counter
from pathlib import Path

import pytest

pytestmark = pytest.mark.expensive

hypothesis = pytest.importorskip("hypothesis")
from helpers import TINY  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from tuning import cli, config, gainset, registry  # noqa: E402
from tuning import parameterisation as pz  # noqa: E402

FAST_EXAMPLES = 30
HANG_S = 300

# ----------------------------------------------------------------------------- strategies

NAN, INF = math.nan, math.inf
#: Values a hostile user writes where a number (or anything) is meant.
HOSTILE = [
    0,
    -1,
    0.5,
    1.0,
    2.0,
    3,
    16.0,
    1e-300,
    1e-9,
    1e9,
    1e12,
    1e308,
    -1e308,
    2**31 - 1,
    2**63,
    10**30,
    NAN,
    INF,
    -INF,
    "1",
    "",
    "abc",
    True,
    False,
    None,
    [],
    {},
    [1, 2],
    [2, 1],
    {"low": 1, "high": 2},
    {"low": 2, "high": 1, "log": True},
    [[[[1]]]],
]


def _leaves(d: dict, prefix=()):
    for k, v in d.items():
        if isinstance(v, dict) and not config._is_range_dict(v):
            yield from _leaves(v, (*prefix, k))
        else:
            yield (*prefix, k)


PATHS = sorted(_leaves(config.DEFAULTS))
SECTIONS = sorted({p[:i] for p in PATHS for i in range(1, len(p))})


def _set(d: dict, path, value) -> None:
    for k in path[:-1]:
        if not isinstance(d.get(k), dict):
            d[k] = {}
        d = d[k]
    d[path[-1]] = value


def _deep(n: int) -> str:
    """JSON text of arrays nested ``n`` deep (beyond what a recursive parser takes)."""
    return "[" * n + "]" * n


mutation = st.one_of(
    st.tuples(st.just("set"), st.sampled_from(PATHS), st.sampled_from(HOSTILE)),
    st.tuples(st.just("whole"), st.sampled_from(PATHS), st.integers(0, 40)),  # 16 -> 16.0
    st.tuples(st.just("float"), st.sampled_from(PATHS), st.floats(allow_nan=True)),
    st.tuples(st.just("int"), st.sampled_from(PATHS), st.integers(-(2**70), 2**70)),
    st.tuples(st.just("unknown"), st.sampled_from(SECTIONS), st.text(max_size=5)),
    st.tuples(st.just("section"), st.sampled_from(SECTIONS), st.sampled_from(HOSTILE)),
)


@st.composite
def configs(draw):
    """The JSON text of a config: TINY with a few mutations, or something that is no config."""
    shape = draw(st.sampled_from(["mutated"] * 8 + ["deep", "array", "broken", "empty"]))
    if shape == "deep":
        return '{"objective": {"error_weights": ' + _deep(100_000) + "}}"
    if shape == "array":
        return "[1, 2, 3]"
    if shape == "broken":
        return '{"seed": '
    if shape == "empty":
        return ""
    cfg = json.loads(json.dumps(TINY))
    for kind, path, value in draw(st.lists(mutation, min_size=0, max_size=3)):
        if kind == "whole":
            value = float(value)
        elif kind == "unknown":
            path, value = (*path, value or "x"), 1
        _set(cfg, path, value)
    return json.dumps(cfg)  # NaN and Infinity as Python writes them: a reader must cope


def _paper_variables(controller):
    param = pz.for_controller(controller)
    return gainset.variables_to_json(param.from_gains(registry.paper_gains(controller)))


@st.composite
def gain_files(draw):
    controller = draw(st.sampled_from(["dob", "dob", "computed_torque", "adaptive"]))
    doc = {"format": gainset.FORMAT, "controller": controller,
           "variables": _paper_variables(controller)}  # fmt: skip
    shape = draw(st.sampled_from(["paper"] * 3 + ["mutated"] * 6 + ["deep", "array", "format"]))
    if shape == "deep":
        return '{"format": "dobjax-gainset/1", "variables": ' + _deep(100_000) + "}"
    if shape == "array":
        return "[]"
    if shape == "format":
        doc["format"] = draw(st.sampled_from(HOSTILE))
    if shape == "mutated":
        key = draw(st.sampled_from(sorted(doc["variables"])))
        value = draw(st.one_of(
            st.sampled_from(HOSTILE),
            st.sampled_from([800.0, -800.0, 0.0, 1e308]).map(
                lambda x, k=key: [x] * len(doc["variables"][k])
                if isinstance(doc["variables"][k], list) else x),
        ))  # fmt: skip
        what = draw(st.sampled_from(["value", "value", "drop", "controller"]))
        if what == "value":
            doc["variables"][key] = value
        elif what == "drop":
            del doc["variables"][key]
        else:
            doc["controller"] = draw(st.sampled_from(["dob", "adaptive", "nope", 1, None]))
    return json.dumps(doc)


NUMBERS = ["1", "2", "0", "-1", "1.0", "2.0", "1.5", "1e3", "1e12", "inf", "nan", "", "abc",
           "9223372036854775807", "2147483647", "4294967296"]  # fmt: skip
HORIZONS = ["0.01", "0.02", "0.02", "0", "-1", "inf", "-inf", "nan", "1e9", "0.0015", "abc",
            "200", "1e308"]  # fmt: skip
OUTS = ["o", "newdir/sub/o", "", ".", "taken/o", "taken"]


@st.composite
def arguments(draw):
    """``(argv, files)``: a command line and the files it names (config, gain files)."""
    command = draw(st.sampled_from(["tune", "evaluate", "reproduce"]))
    files = {"taken": "I am a file"}
    argv = [command]

    def maybe(flag, values, p=0.3):
        if draw(st.floats(0, 1)) < p:
            argv.extend([flag, draw(st.sampled_from(values))])

    if command != "reproduce" and draw(st.booleans()):
        files["c.json"] = draw(configs())
        argv += ["--config", "c.json"]
    if command == "tune":
        if draw(st.floats(0, 1)) < 0.3:
            files["init.gains.json"] = draw(gain_files())
            argv += ["--init", "init.gains.json"]
        maybe("--method", ["lbfgs", "adam", "cmaes", "bfgs"], 0.3)
        maybe("--controller", ["dob", "computed_torque", "sliding_mode", "adaptive"], 0.2)
        maybe("--steps", NUMBERS)
        maybe("--starts", NUMBERS, 0.15)
        maybe("--seed", NUMBERS)
        if draw(st.floats(0, 1)) < 0.1:
            argv.append("--resume")
            files["o.json.ckpt.npz"] = draw(st.sampled_from(["PK\x03\x04", "", "garbage"]))
        out = draw(st.sampled_from(OUTS)) + ".json"
        argv += ["--out", out.replace("taken.json", "taken")]
    elif command == "evaluate":
        n = draw(st.integers(1, 2))
        for i in range(n):
            files[f"g{i}.gains.json"] = draw(gain_files())
        argv += ["--gains", *(f"g{i}.gains.json" for i in range(n))]
        maybe("--scenarios", NUMBERS)
        maybe("--seed", NUMBERS, 0.2)
        maybe("--chunk", NUMBERS, 0.2)
        maybe("--memory-budget", NUMBERS, 0.15)
        maybe("--controller", ["dob", "adaptive"], 0.1)
        if draw(st.booleans()):
            argv.append("--no-paper")
        argv += ["--out", draw(st.sampled_from(OUTS))]
    else:
        if draw(st.floats(0, 1)) < 0.3:
            files["r.gains.json"] = draw(gain_files())
            argv += ["--gains", "r.gains.json"]
        argv += ["--horizon", draw(st.sampled_from(HORIZONS))]
        if draw(st.floats(0, 1)) < 0.8:
            argv.append("--no-step-check")
        argv += ["--out", draw(st.sampled_from(OUTS))]
    if draw(st.floats(0, 1)) < 0.05:
        argv.append(draw(st.sampled_from(["--bogus", "--steps", "-x"])))
    return argv, files


# ----------------------------------------------------------------------------- the contract

COUNTS: Counter = Counter()


class Hang(BaseException):
    pass


def _refuse_constant(name):
    raise ValueError(f"non-standard JSON constant {name}")


def _snapshot(root: Path) -> set[str]:
    return {str(p.relative_to(root)) + ("/" if p.is_dir() else "") for p in root.rglob("*")}


def check_contract(argv, files) -> str:
    """Runs one case in a fresh folder; asserts the contract; returns ``"exit 0"`` or
    ``"exit 2"``."""
    old_cwd = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="dobjax-fuzz-") as tmp:
        root = Path(tmp)
        for name, text in files.items():
            (root / name).write_text(text)
        before = _snapshot(root)
        out, err = _io.StringIO(), _io.StringIO()
        os.chdir(root)

        def on_alarm(signum, frame):
            raise Hang(f"{argv} ran past {HANG_S} s")

        # CPU time, not wall time: a run starved by a busy machine is no hang
        previous = signal.signal(signal.SIGPROF, on_alarm)
        signal.setitimer(signal.ITIMER_PROF, HANG_S)
        try:
            with warnings.catch_warnings(record=True) as caught, \
                    contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):  # fmt: skip
                warnings.simplefilter("always")
                try:
                    code = cli.main(list(argv))
                except SystemExit as e:  # argparse
                    code = e.code
        except Hang:
            COUNTS["hang"] += 1
            raise
        finally:
            signal.setitimer(signal.ITIMER_PROF, 0)
            signal.signal(signal.SIGPROF, previous)
            os.chdir(old_cwd)
        err_text = err.getvalue()
        after = _snapshot(root)
        assert "Traceback" not in err_text, err_text
        if code == 2:
            lines = err_text.strip().splitlines()
            if len(lines) != 1:
                COUNTS["not one line"] += 1
            assert len(lines) == 1, (argv, err_text[-3000:])
            if after != before:
                COUNTS["leftover"] += 1
            assert after == before, (argv, lines, sorted(after ^ before))
            return "exit 2"
        assert code == 0, (argv, code, err_text[-3000:])
        new = sorted(after - before)
        assert not [n for n in new if n.endswith(".tmp")], new
        bad = [str(w.message) for w in caught]
        if bad:
            COUNTS["warning"] += 1
        assert not bad, (argv, bad)
        for name in new:
            if name.endswith(".json"):
                try:
                    json.loads((root / name).read_text(), parse_constant=_refuse_constant)
                except ValueError:
                    COUNTS["nan"] += 1
                    raise
        return "exit 0"


def _run(argv_files):
    argv, files = argv_files
    outcome = check_contract(argv, files)
    COUNTS[outcome] += 1
    COUNTS["examples"] += 1
    path = os.environ.get("DOBJAX_FUZZ_REPORT")
    if path:  # the counts so far, for a long run watched from outside
        Path(path).write_text(json.dumps(dict(sorted(COUNTS.items()))) + "\n")


COMMON = {"deadline": None, "database": None, "print_blob": True,
          "suppress_health_check": list(HealthCheck)}  # fmt: skip


@pytest.mark.slow
@settings(max_examples=FAST_EXAMPLES, derandomize=True, **COMMON)
@given(arguments())
def test_fuzz_fast(argv_files):
    _run(argv_files)


LONG = int(os.environ.get("DOBJAX_FUZZ_EXAMPLES", "0") or 0)


@pytest.mark.fuzz_long
@pytest.mark.skipif(LONG <= 0, reason="the long fuzz profile: set DOBJAX_FUZZ_EXAMPLES=1000")
@settings(max_examples=max(LONG, 1), **COMMON)
@given(arguments())
def test_fuzz_long(argv_files):
    _run(argv_files)


@pytest.fixture(scope="module", autouse=True)
def report():
    yield
    if not COUNTS:
        return
    line = json.dumps(dict(sorted(COUNTS.items())))
    print(f"\nfuzz counts: {line}", file=sys.__stderr__)
    path = os.environ.get("DOBJAX_FUZZ_REPORT")
    if path:
        Path(path).write_text(line + "\n")
