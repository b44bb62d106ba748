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

The surfaces added since (issue 35) have properties of their own, each with the same contract
(a value, or one-line :class:`~tuning.errors.UserError`; never another exception, a hang, a
partial file or a NaN): random tasks (references, disturbance terms, their jitter) through
``tuning.config.load`` and the reference's valid region; sample files (random bytes, ragged
rows, NaN, infinity, huge and special files) through ``tuning.tasks.read_samples``; gain files
recording a random task through ``tuning.gainset.read`` and ``dobjax reproduce``'s scenario of
it; random goal lists through ``tuning.config.load``; and ``python -m tuning.pareto`` argument
lists (its tunes replaced by a stand-in, so that only the command's checks and output run).
Each runs :data:`FAST_SURFACE_EXAMPLES` derandomised examples in the everyday subset (pure
validation: no rollout is compiled) and ``DOBJAX_FUZZ_EXAMPLES`` in the long profile; the CLI
property above also draws tasks and sample files into its configs.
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

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from helpers import TINY  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from tuning import cli, config, gainset, registry  # noqa: E402
from tuning import parameterisation as pz  # noqa: E402

FAST_EXAMPLES = 30
#: Examples of each new surface's property in the everyday subset.
FAST_SURFACE_EXAMPLES = 25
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


# ----------------------------------------------------------------------------- tasks


def chance(draw, p: float) -> bool:
    """True with probability ``p`` (about; hypothesis favours small integers, so the rare
    branch is the one of large draws, and shrinking leaves it)."""
    return draw(st.integers(0, 999)) >= 1000 * (1 - p)


#: A number as a task writes it: mostly plausible, sometimes hostile.
task_number = st.one_of(
    st.floats(-2.0, 4.0),
    st.floats(-2.0, 4.0),
    st.sampled_from([0.0, 1e-3, -1e-3, 1e-300, 1e300, -1e300, 1e-70, NAN, INF, -INF]),
    st.sampled_from(["1", True, None, [], {}]),
)
#: Increasing times from 0 within TINY's horizon (0.02 s): a valid task's.
increasing = st.lists(st.floats(1e-4, 0.003), min_size=1, max_size=6).map(
    lambda steps: [float(t) for t in np.cumsum([0.0, *steps])]
)
#: Times on a short horizon: increasing, or not.
task_times = st.one_of(
    increasing,
    increasing,
    increasing,
    st.lists(st.floats(0.0, 0.02), min_size=0, max_size=5),
    st.lists(task_number, min_size=0, max_size=4),
    st.sampled_from(HOSTILE),
)
#: The sample files a task may name (written by :func:`sample_file_contents` where drawn).
SAMPLE_FILES = ["s.csv", "s.json", "missing.csv", "", "folder", "/dev/zero", 1, None]


@st.composite
def task_rows(draw, count=None):
    """Rows of task numbers, one per time (``count``) and mostly one per axis (2)."""
    count = draw(st.integers(0, 5)) if count is None else count
    width = draw(st.sampled_from([2, 2, 2, 1, 3]))
    return draw(st.lists(st.lists(task_number, min_size=width, max_size=width),
                         min_size=count, max_size=count))  # fmt: skip


@st.composite
def references(draw):
    kind = draw(st.sampled_from(["sinusoid", "waypoints", "waypoints", "waypoints", "samples",
                                 "hostile", "unknown"]))  # fmt: skip
    if kind == "hostile":
        return draw(st.sampled_from(HOSTILE))
    if kind == "unknown":
        return {"kind": draw(st.sampled_from(["bezier", "", 1, None]))}
    ref: dict = {"kind": kind}
    if kind == "samples":
        ref["file"] = draw(st.sampled_from(SAMPLE_FILES))
    elif kind == "waypoints":
        times = draw(task_times)
        ref["times"] = times
        n = len(times) if isinstance(times, list) else 2
        # the arm: phi anywhere, l mostly inside (1e-3, 100) m; sometimes anything
        ref["positions"] = draw(st.one_of(
            st.lists(st.tuples(st.floats(-4, 4), st.floats(0.5, 1.5)).map(list), min_size=n,
                     max_size=n),
            # the arm's l near or through zero, the two-link arm's joints far apart
            st.lists(st.tuples(st.floats(-4, 4), st.floats(-0.2, 1.5)).map(list), min_size=n,
                     max_size=n),
            task_rows(n), task_rows(),
        ))  # fmt: skip
        if draw(st.booleans()):
            ref["profile"] = draw(st.sampled_from(["min_jerk", "spline", "linear", 1]))
    if chance(draw, 0.05):
        ref["speed"] = 1
    return ref


@st.composite
def disturbance_terms(draw):
    kind = draw(st.sampled_from(["steps", "steps", "ramps", "ramps", "samples", "hostile"]))
    if kind == "hostile":
        return draw(st.sampled_from(HOSTILE))
    if kind == "samples":
        return {"kind": "samples", "file": draw(st.sampled_from(SAMPLE_FILES))}
    times = draw(task_times)
    count = len(times) if isinstance(times, list) else 1
    values = draw(task_rows(count))
    if kind == "steps":
        return {"kind": "steps", "times": times, "values": values}
    finite = isinstance(times, list) and all(
        isinstance(t, float) and math.isfinite(t) for t in times
    )
    later = [t + 0.005 for t in times] if finite else []  # each ramp 5 ms long
    end = draw(st.one_of(st.just(later), task_times))
    return {"kind": "ramps", "start": times, "end": end, "values": values}


@st.composite
def tasks_json(draw):
    """A config's ``"task"`` section (or something that is none)."""
    if chance(draw, 0.05):
        return draw(st.sampled_from(HOSTILE))
    task = {}
    if chance(draw, 0.8):
        task["reference"] = draw(references())
    if chance(draw, 0.7):
        task["disturbance"] = draw(st.one_of(
            st.none(), disturbance_terms(),
            st.lists(disturbance_terms(), min_size=0, max_size=3),
        ))  # fmt: skip
    return task


jitter_range = st.one_of(
    st.floats(-0.01, 0.01).map(lambda x: [min(x, 0.0), max(x, 0.0)]),
    st.sampled_from([0.0, 0.5, [-0.1, 0.1], [0.0, 1.5], [1, 0], NAN, "x"]),
)


@st.composite
def task_jitter(draw):
    keys = ["waypoint_time", "waypoint_position", "step_time", "step_value_scale"]
    chosen = draw(st.lists(st.sampled_from(keys), unique=True, max_size=3))
    return {k: draw(jitter_range) for k in chosen}


#: A sample row's values: the arm's (phi, l) inside its region, mostly.
sample_values = st.tuples(st.floats(-4.0, 4.0), st.floats(0.5, 1.5)).map(list)
#: What a corrupted cell holds.
BAD_CELLS = ["nan", "inf", "-Infinity", "1e999", "", "abc", "0x10", "1_0", " 1 ", "1e-400"]


@st.composite
def sample_file_contents(draw, prefer: str | None = None):
    """The bytes of a sample file: a valid one (CSV or JSON, per ``prefer`` mostly), one with a
    single corruption (a bad cell, a ragged row, two times swapped, a repeated row), or random
    CSV rows, JSON or bytes."""
    shapes = ["csv", "json"] if prefer is None else [prefer] * 4 + ["csv", "json"]
    shape = draw(st.sampled_from([*shapes, "bytes"] if chance(draw, 0.1) else shapes))
    if shape == "bytes":
        return draw(st.binary(max_size=200))
    mode = draw(st.sampled_from(["valid"] * 4 + ["corrupt"] * 3 + ["random"] * 2))
    if mode == "random":
        n = draw(st.integers(0, 8))
        times = draw(st.lists(st.one_of(st.floats(0.0, 0.02), task_number), min_size=n,
                              max_size=n))  # fmt: skip
        rows = [[t, *draw(st.lists(st.one_of(st.floats(-2, 2), task_number, st.sampled_from(
            BAD_CELLS)), min_size=0, max_size=3))] for t in times]  # fmt: skip
    else:
        times = draw(st.lists(st.floats(1e-4, 0.003), min_size=3, max_size=8).map(
            lambda steps: [float(t) for t in np.cumsum([0.0, *steps])]))  # fmt: skip
        rows = [[t, *draw(sample_values)] for t in times]
        if mode == "corrupt":
            i = draw(st.integers(0, len(rows) - 1))
            how = draw(st.sampled_from(["cell", "ragged", "swap", "repeat"]))
            if how == "cell":
                rows[i][draw(st.integers(0, 2))] = draw(st.sampled_from([*BAD_CELLS, NAN, INF]))
            elif how == "ragged":
                rows[i] = rows[i][: draw(st.integers(0, 2))] or rows[i] + [0.5]
            elif how == "swap" and i > 0:
                rows[i][0], rows[i - 1][0] = rows[i - 1][0], rows[i][0]
            else:
                rows.insert(i, list(rows[i]))
    if shape == "json":
        doc = {"times": [r[0] if r else None for r in rows], "values": [r[1:] for r in rows]}
        if chance(draw, 0.05):
            doc.pop(draw(st.sampled_from(["times", "values"])))
        return json.dumps(doc).encode()  # NaN and Infinity as Python writes them
    text = [",".join(c if isinstance(c, str) else repr(c) for c in r) for r in rows]
    head = ["t,q1,q2"] if draw(st.booleans()) else []
    return ("\n".join(head + text) + "\n").encode()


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
    if chance(draw, 0.25):  # a task, its jitter, and its sample files (s.csv, s.json)
        cfg["task"] = draw(tasks_json())
        if draw(st.booleans()):
            cfg.setdefault("distribution", {})["task"] = draw(task_jitter())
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
    if chance(draw, 0.3):  # the sample files a drawn task may name
        files["s.csv"] = draw(sample_file_contents("csv"))
        files["s.json"] = draw(sample_file_contents("json"))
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


def check_contract(argv, files, main=None) -> str:
    """Runs one case (``main(argv)``, the ``dobjax`` command line by default) in a fresh
    folder; asserts the contract; returns ``"exit 0"`` or ``"exit 2"``."""
    old_cwd = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="dobjax-fuzz-") as tmp:
        root = Path(tmp)
        for name, text in files.items():
            if isinstance(text, bytes):
                (root / name).write_bytes(text)
            else:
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
                    code = (main or cli.main)(list(argv))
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
@pytest.mark.expensive
@settings(max_examples=FAST_EXAMPLES, derandomize=True, **COMMON)
@given(arguments())
def test_fuzz_fast(argv_files):
    _run(argv_files)


LONG = int(os.environ.get("DOBJAX_FUZZ_EXAMPLES", "0") or 0)


@pytest.mark.fuzz_long
@pytest.mark.expensive
@pytest.mark.skipif(LONG <= 0, reason="the long fuzz profile: set DOBJAX_FUZZ_EXAMPLES=1000")
@settings(max_examples=max(LONG, 1), **COMMON)
@given(arguments())
def test_fuzz_long(argv_files):
    _run(argv_files)


# ----------------------------------------------------------------------------- new surfaces


@contextlib.contextmanager
def _in_folder(files: dict):
    """A fresh working folder holding ``files`` (text or bytes) and a subfolder ``folder``;
    a run past :data:`HANG_S` seconds of CPU time in it raises :class:`Hang`."""
    old_cwd = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="dobjax-fuzz-") as tmp:
        root = Path(tmp)
        (root / "folder").mkdir()
        for name, content in files.items():
            if isinstance(content, bytes):
                (root / name).write_bytes(content)
            else:
                (root / name).write_text(content)

        def on_alarm(signum, frame):
            raise Hang(f"ran past {HANG_S} s")

        previous = signal.signal(signal.SIGPROF, on_alarm)
        signal.setitimer(signal.ITIMER_PROF, HANG_S)
        os.chdir(root)
        try:
            yield root
        except Hang:
            COUNTS["hang"] += 1
            raise
        finally:
            signal.setitimer(signal.ITIMER_PROF, 0)
            signal.signal(signal.SIGPROF, previous)
            os.chdir(old_cwd)


def _one_line(e: BaseException, outcome: str) -> str:
    """A refusal: its message is one non-empty line."""
    from tuning.errors import UserError

    assert isinstance(e, UserError), repr(e)
    msg = str(e)
    if not msg or "\n" in msg:
        COUNTS["not one line"] += 1
    assert msg and "\n" not in msg, repr(msg)
    return outcome


def _finite_reference(spec) -> None:
    """A reference spec's path (q, q', q'' on its grid) is finite: nothing a report could show
    as NaN."""
    from tuning import tasks

    if spec is None:
        return
    for a in tasks.path(spec):
        if not np.all(np.isfinite(a)):
            COUNTS["nan"] += 1
        assert np.all(np.isfinite(a))


def _finite_task_scenario(scenario, horizon: float) -> None:
    from dobjax import scenario as S  # noqa: N812

    for t in np.linspace(0.0, horizon, 5):
        r = S.reference_at(scenario.reference, t)
        d = S.disturbance_at(scenario.disturbance, t)
        for a in (r.q, r.dq, r.ddq, d):
            if not np.all(np.isfinite(np.asarray(a))):
                COUNTS["nan"] += 1
            assert np.all(np.isfinite(np.asarray(a))), (t, a)


def _count(surface: str, outcome: str) -> None:
    COUNTS[f"{surface}: {outcome}"] += 1
    COUNTS["examples"] += 1
    path = os.environ.get("DOBJAX_FUZZ_REPORT")
    if path:
        Path(path).write_text(json.dumps(dict(sorted(COUNTS.items()))) + "\n")


@st.composite
def task_cases(draw):
    """``(config, files)``: TINY on the arm or the two-link arm with a drawn task and jitter,
    and the sample files it may name."""
    cfg = json.loads(json.dumps(TINY))
    cfg["plant"] = draw(st.sampled_from(["arm", "arm", "two_link"]))
    cfg["task"] = draw(tasks_json())
    if chance(draw, 0.4):
        cfg.setdefault("distribution", {})["task"] = draw(task_jitter())
    files = {
        "s.csv": draw(sample_file_contents("csv")),
        "s.json": draw(sample_file_contents("json")),
    }
    return cfg, files


def check_task(cfg_json: dict, files: dict) -> str:
    """A config with a task: refused in one line, or valid with a finite reference and
    disturbance that stays in the plant's valid region (:func:`tuning.tasks.check_config`)."""
    from tuning import tasks
    from tuning.errors import UserError
    from tuning.schema import ConfigError

    with _in_folder(files):
        try:
            cfg = config.load(None, cfg_json)
        except UserError as e:
            return _one_line(e, "refused")
        try:
            tasks.check_config(cfg, ConfigError)
        except UserError as e:
            return _one_line(e, "refused (valid region)")
        _finite_reference(cfg.parsed["task.reference"])
        _finite_task_scenario(config.distribution(cfg).centre, cfg.simulation.horizon)
        return "accepted"


@st.composite
def sample_cases(draw):
    """``(path, files)``: a sample file of drawn content, or one that is no text file."""
    kind = draw(st.sampled_from(["content"] * 8 + ["huge", "fifo", "dev", "folder", "missing"]))
    if kind == "content":
        name = "s" + draw(st.sampled_from([".csv", ".json", ".txt", ".CSV", ".JSON"]))
        return name, {name: draw(sample_file_contents("json" if "json" in name.lower() else "csv"))}
    if kind == "huge":
        return "huge.csv", {"huge.csv": draw(st.integers(1, 2**40))}  # sparse, beyond the limit
    path = {"fifo": "fifo.csv", "dev": "/dev/zero", "folder": "folder", "missing": "none.csv"}
    return path[kind], {"fifo.csv": "FIFO"} if kind == "fifo" else {}


def check_samples(path: str, files: dict) -> str:
    """A sample file: refused in one line, or at least 4 finite samples at increasing times,
    one value per axis."""
    from tuning import io, tasks
    from tuning.errors import UserError
    from tuning.schema import ConfigError

    special = {k: v for k, v in files.items() if not isinstance(v, str | bytes)}
    plain = {k: v for k, v in files.items() if isinstance(v, str | bytes) and v != "FIFO"}
    with _in_folder(plain) as root:
        for name, extra in special.items():  # a sparse file beyond the size limit
            with open(root / name, "wb") as f:
                f.truncate(io.MAX_INPUT_BYTES + extra)
        if files.get("fifo.csv") == "FIFO":
            if not hasattr(os, "mkfifo"):
                return "skipped (no FIFO here)"
            os.mkfifo(root / "fifo.csv")
        if path == "/dev/zero" and not Path(path).exists():
            return "skipped (no /dev/zero here)"
        try:
            t, v = tasks.read_samples(path, "task.reference.file", 2, ConfigError)
        except UserError as e:
            return _one_line(e, "refused")
        t, v = np.asarray(t), np.asarray(v)
        assert t.shape[0] >= tasks.MIN_SAMPLES and v.shape == (t.shape[0], 2)
        assert np.all(np.isfinite(t)) and np.all(np.isfinite(v)) and np.all(np.diff(t) > 0)
        return "accepted"


_TUNED_DOB = Path(__file__).resolve().parents[1] / "results" / "tuned_dob.json"


@st.composite
def gain_task_cases(draw):
    """``(document, files)``: the tuned arm DOB's gain file recording a drawn task."""
    doc = json.loads(_TUNED_DOB.read_text())
    doc["config"]["task"] = draw(tasks_json())
    if chance(draw, 0.3):
        doc["config"]["distribution"]["task"] = draw(task_jitter())
    files = {
        "s.csv": draw(sample_file_contents("csv")),
        "s.json": draw(sample_file_contents("json")),
    }
    return doc, files


def check_gain_task(doc: dict, files: dict) -> str:
    """A gain file recording a task: refused in one line by the reader, or read; then the
    scenario ``dobjax reproduce --gains`` runs: refused in one line, or finite."""
    from tuning import reproduce
    from tuning.errors import UsageError, UserError

    with _in_folder({**files, "g.json": json.dumps(doc)}):
        try:
            _, _, _, read = gainset.read("g.json")
        except UserError as e:
            return _one_line(e, "refused (gain file)")
        try:
            sc = reproduce.gain_file_scenario(read, "g.json", 5.0, UsageError)
        except UserError as e:
            return _one_line(e, "refused (reproduce)")
        if sc is not None:
            _finite_task_scenario(sc, 5.0)
        return "accepted"


@st.composite
def valid_goals(draw):
    """A goal the parser takes (but on saturated_fraction without a limit, or a CVaR level at
    its edge): a metric, a statistic, a positive bound (one or one per axis/input)."""
    stat = draw(st.sampled_from(["mean", "max", "cvar"]))
    bound = st.floats(1e-300, 1e6)
    g = {
        "metric": draw(
            st.sampled_from(
                [
                    "rms_error",
                    "max_abs_error",
                    "rms_control",
                    "control_variation_per_s",
                    "max_abs_control",
                    "saturated_fraction",
                ]
            )
        ),
        "stat": stat,
        "bound": draw(st.one_of(bound, st.lists(bound, min_size=2, max_size=2))),
    }
    if stat == "cvar" and draw(st.booleans()):
        g["alpha"] = draw(st.floats(0.0, 0.999))
    return g  # fmt: skip


goal_objects = st.fixed_dictionaries(
    {
        "metric": st.sampled_from(["rms_error", "max_abs_error", "rms_control",
                                   "control_variation_per_s", "max_abs_control",
                                   "saturated_fraction", "peak", 1]),
        "stat": st.sampled_from(["mean", "max", "cvar", "cvar", "median", None]),
        "bound": st.one_of(task_number, st.floats(1e-300, 1e6),
                           st.lists(st.one_of(task_number, st.floats(1e-300, 1e6)), max_size=3)),
    },
    optional={"alpha": st.one_of(st.floats(0, 1), task_number), "weight": st.just(1)},
)  # fmt: skip


@st.composite
def goal_cases(draw):
    cfg = json.loads(json.dumps(TINY))
    goal = st.one_of(valid_goals(), valid_goals(), valid_goals(), goal_objects)
    hostile = chance(draw, 0.1)
    cfg["goals"] = draw(st.sampled_from(HOSTILE) if hostile else st.lists(goal, max_size=4))
    if draw(st.booleans()):  # saturated_fraction needs a limit
        limit = [[300.0, 300.0]] * 4 + [[300.0], None, -1, [0.0, 1.0]]
        cfg["actuator"] = {"limit": draw(st.sampled_from(limit))}
    if chance(draw, 0.4):
        cfg.setdefault("optimizer", {})["method"] = draw(
            st.sampled_from(["lbfgs", "adam", "cmaes", "epigraph"])
        )
    if chance(draw, 0.3):
        cfg.setdefault("objective", {})["aggregate"] = draw(
            st.sampled_from(["mean", "max", "cvar", "median"])
        )
    return cfg


def check_goals(cfg_json: dict) -> str:
    """A config with a drawn goal list: refused in one line, or a valid config."""
    from tuning.errors import UserError

    with _in_folder({}):
        try:
            cfg = config.load(None, cfg_json)
        except UserError as e:
            return _one_line(e, "refused")
        assert config.load(None, cfg.to_dict()) == cfg  # what a file records loads back
        return "accepted"


def _fake_sweep(base, metric, stat, alpha=None, **kw):
    """A stand-in for :func:`tuning.pareto.sweep`: one point per bound and the unconstrained
    one, reported to ``on_point`` as a sweep does; only the command's checks and output run."""
    steps = kw.get("fractions") or kw.get("bounds") or []
    points = []
    for i, s in enumerate([None, *steps]):
        v = None if s is None else (s if isinstance(s, list) else [s, s])
        points.append({
            "label": "unconstrained" if s is None else str(s), "fraction": None, "bound": v,
            "training": [1.0 + i, 2.0], "heldout": [1.1 + i, 2.1],
            "met": None if s is None else bool(i % 2), "heldout_rms_error": [1e-3 / (i + 1), 1e-4],
            "heldout_max_rms_error": [2e-3, 2e-4], "heldout_diverged": 0, "heldout_n": 2,
            "reason": "grad_tol", "method_reason": None, "iterations": 3, "rollouts": 9,
            "final_cost": 1e-6, "optimisation_s": 0.1, "wall_s": 0.2, "start": "fake",
            "continuation": False, "gains": {}, "variables": {},
        })  # fmt: skip
        if kw.get("on_point") is not None:
            kw["on_point"](points)
    return points


PARETO_VALUES = ["0.8", "0.8,0.5", "1:2", "2:1,0.5", "", ",", "nan", "-1", "0", "a", "1e400",
                 "0.5,0.5", "1:2:3", "1e-300"]  # fmt: skip


@st.composite
def pareto_arguments(draw):
    """``(argv, files)`` of ``python -m tuning.pareto``."""
    results = (_TUNED_DOB.parent / "pareto_deployable.json").read_text()
    files = {"taken": "I am a file", "sweep.json": results, "empty.json": "{}",
             "gains.json": _TUNED_DOB.read_text(), "tiny.json": json.dumps(TINY),
             "bad.json": draw(configs())}  # fmt: skip
    argv = []

    def maybe(flag, values, p=0.3):
        if chance(draw, p):
            argv.extend([flag, draw(st.sampled_from(values))])

    outs = ["p.json", "new/p.json", "", "folder", "taken", "taken/p.json", "/proc/p.json"]
    figures = ["p.png", "new/f.png", "p.json", "sweep.json", "/dev/null", "/proc/f.png", "folder"]
    if chance(draw, 0.3):
        argv += [
            "--replot",
            draw(
                st.sampled_from(
                    [
                        "sweep.json",
                        "empty.json",
                        "gains.json",
                        "missing.json",
                        "/dev/zero",
                        "folder",
                    ]
                )
            ),
        ]
        maybe("--figure", figures, 0.8)
    else:
        maybe("--config", ["tiny.json", "bad.json", "missing.json"], 0.6)
        maybe("--metric", ["rms_error", "control_variation_per_s", "max_abs_control",
                           "saturated_fraction", "peak"], 0.9)  # fmt: skip
        maybe("--stat", ["mean", "max", "cvar", "median"], 0.3)
        maybe("--alpha", ["0.5", "1", "-1", "nan", "x"], 0.1)
        which = draw(st.sampled_from(["--fractions", "--bounds", None]))
        if which is not None:
            argv += [which, draw(st.sampled_from(PARETO_VALUES))]
        maybe("--steps", ["1", "0", "-1", "x"], 0.2)
        maybe("--seed", ["1", "-1", "x"], 0.1)
        maybe("--out", outs, 0.9)
        maybe("--figure", figures, 0.4)
    maybe("--xscale", ["log", "linear", "cubic"], 0.1)
    return argv, files


def check_pareto(argv, files) -> str:
    from tuning import pareto

    mp = pytest.MonkeyPatch()
    mp.setattr(pareto, "sweep", _fake_sweep)
    try:
        return check_contract(argv, files, main=pareto.main)
    finally:
        mp.undo()


SURFACES = {
    "task": (task_cases(), lambda case: check_task(*case)),
    "samples": (sample_cases(), lambda case: check_samples(*case)),
    "gain file task": (gain_task_cases(), lambda case: check_gain_task(*case)),
    "goals": (goal_cases(), check_goals),
    "pareto": (pareto_arguments(), lambda case: check_pareto(*case)),
}


def _surface_test(name: str, examples: int, **marks):
    strategy, check = SURFACES[name]

    @settings(max_examples=max(examples, 1), **marks, **COMMON)
    @given(strategy)
    def run(case):
        _count(name, check(case))

    return run


#: The surfaces of the everyday subset (validation only, well under a second an example); the
#: others (a full recorded config loaded, a figure drawn per example) are marked expensive.
EVERYDAY = ("goals", "samples", "task")


@pytest.mark.parametrize(
    "name",
    [
        n if n in EVERYDAY else pytest.param(n, marks=pytest.mark.expensive)
        for n in sorted(SURFACES)
    ],
)
def test_new_surfaces_fast(name):
    """Each new surface's property on :data:`FAST_SURFACE_EXAMPLES` derandomised examples."""
    _surface_test(name, FAST_SURFACE_EXAMPLES, derandomize=True)()


@pytest.mark.fuzz_long
@pytest.mark.expensive
@pytest.mark.skipif(LONG <= 0, reason="the long fuzz profile: set DOBJAX_FUZZ_EXAMPLES=1000")
@pytest.mark.parametrize("name", sorted(SURFACES))
def test_new_surfaces_long(name):
    """``DOBJAX_FUZZ_EXAMPLES`` random examples of each new surface."""
    _surface_test(name, LONG)()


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
