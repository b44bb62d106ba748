"""``dobjax export --gains FILE --out DIR``: a gain file's sampled-data controller as C99.

:func:`build` reads and checks everything before anything is written: the gain file (its
controller, plant, gains and recorded config), the control period (the file's
``simulation.control_period``, or ``--period`` for a file tuned without one), the loop the
file was tuned through (:func:`tuning.loop.loop_of`: the controller with its anti-windup, the
delay, the discretisation, the actuator's limit), the C (:func:`tuning.export.generate`) and the
golden samples. :func:`write` then writes the folder:

- ``dobjax_controller.h``, ``dobjax_controller.c``: the controller (docs/export.md);
- ``params.json``: the gains and constants written into the C, the loop, the state layout and
  the source gain file with its SHA-256;
- ``golden.csv``: consecutive samples ``(x, ref, u)`` of the Python sampled-data controller
  (:func:`dobjax.simulate`) on one scenario drawn from the gain file's distribution;
- ``test_golden.c`` and a ``Makefile``: ``make test`` replays the golden file through the C
  and fails beyond 1e-9 relative.

:func:`closed_loop_difference` closes the compiled C (through ``ctypes``) around dobjax's own
plant and compares it with :func:`dobjax.simulate` on the same loop.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import shutil
import subprocess
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dobjax import SampledData, SaveTrajectory
from dobjax.loop import ActuatorLimit, ClosedLoop
from dobjax.sampling import sample_scenarios
from dobjax.scenario import Scenario, initial_state, reference_at
from tuning import config, gainset, io
from tuning.errors import UsageError
from tuning.export.generate import ExportError, Generated, flat_reference, generate
from tuning.problem import Rollout

FORMAT = "dobjax-export/1"
#: The golden file's default length: consecutive samples of the Python controller.
GOLDEN_SAMPLES = 10_000
#: The seed of the golden scenario's draw from the gain file's distribution.
GOLDEN_SEED = 0
#: The golden replay's tolerance: |u_C - u_Python| <= TOLERANCE * max(|u_Python|, 1).
TOLERANCE = 1e-9
#: How the tests and ``make test`` compile the C.
CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2", "-ffp-contract=off")
FILES = (
    "dobjax_controller.h", "dobjax_controller.c", "params.json", "golden.csv", "test_golden.c",
    "Makefile",
)  # fmt: skip


class Export(NamedTuple):
    """Everything :func:`write` writes, computed and checked."""

    files: dict[str, str]  # file name -> text
    generated: Generated
    loop: ClosedLoop
    gains: Any
    scenario: Scenario
    dt: float
    golden: tuple[np.ndarray, np.ndarray, np.ndarray]  # x (S, 2n), ref (S, 3n), u (S, n)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def build(gains_file, *, period: float | None = None, samples: int = GOLDEN_SAMPLES) -> Export:
    """Reads the gain file, forms the loop it was tuned through, generates the C and the golden
    samples; raises :class:`ExportError` (or another ``UserError``) naming the problem."""
    path = Path(gains_file)
    name, _, gains, doc = gainset.read(path)
    recorded = doc.get("config")
    if not isinstance(recorded, dict):
        raise ExportError(f"gain file '{path}' records no config (the loop it was tuned in)")
    cfg = config.load(None, recorded)
    sim = cfg.simulation
    if sim.control_period is None and period is None:
        raise ExportError(
            f"gain file '{path}' was tuned without a control period (simulation.control_period "
            "is null): give the period to export at with --period SECONDS"
        )
    if period is not None:
        if not (math.isfinite(period) and period > 0):
            raise UsageError(f"--period must be positive and finite, got {period}")
        if sim.control_period is not None and abs(period - sim.control_period) > 1e-12 * period:
            raise ExportError(
                f"gain file '{path}' was tuned at simulation.control_period = "
                f"{sim.control_period:g} s; --period {period:g} differs (leave it out)"
            )
        sim = dataclasses.replace(sim, control_period=float(period))
    m = round(sim.control_period / sim.dt)
    if m < 1 or abs(m * sim.dt - sim.control_period) > 1e-9 * sim.control_period:
        raise ExportError(
            f"the control period {sim.control_period:g} s is not a whole number of the gain "
            f"file's simulation.dt = {sim.dt:g} s"
        )
    if not 1 <= samples <= 10**7:
        raise UsageError(f"--samples must be between 1 and 10^7, got {samples}")
    from tuning.loop import loop_of

    try:
        loop = loop_of(name, cfg.plant, sim, cfg.actuator)
    except ValueError as e:
        raise ExportError(f"gain file '{path}': {e}") from None
    dist = config.distribution(cfg)
    draw = sample_scenarios(dist, jax.random.PRNGKey(GOLDEN_SEED), 1)
    scenario = jax.tree.map(lambda a: a[0], draw)
    sha = _sha256(path)
    try:
        return assemble(
            loop, gains, scenario, sim.dt, samples,
            description=f"gain file {path.name} (sha256 {sha[:16]}...)",
            params=lambda generated: _params(
                path, sha, name, cfg, sim, loop, gains, generated, samples
            ),
        )  # fmt: skip
    except ExportError as e:
        raise ExportError(f"gain file '{path}' ({name} on {_plant_name(cfg)}): {e}") from None


def assemble(
    loop: ClosedLoop, gains, scenario: Scenario, dt: float, samples: int, *,
    description: str = "", params=None,
) -> Export:  # fmt: skip
    """The files of ``loop``'s controller with ``gains``: the C, the golden samples on
    ``scenario`` (simulated at ``dt``) and ``params(generated)`` as params.json (by default
    the generated constants alone)."""
    x0, r0 = initial_state(scenario), reference_at(scenario.reference, 0.0)
    generated = generate(loop, gains, x0, r0, description=description)
    golden = golden_samples(loop, gains, scenario, dt, samples)
    doc = (
        {"format": FORMAT, "constants": {k: np.asarray(v).tolist()
                                         for k, v in generated.constants.items()}}
        if params is None else params(generated)
    )  # fmt: skip
    files = {
        "dobjax_controller.h": generated.header,
        "dobjax_controller.c": generated.source,
        "params.json": io.dumps_strict(doc, indent=2) + "\n",
        "golden.csv": golden_csv(*golden),
        "test_golden.c": TEST_GOLDEN_C,
        "Makefile": MAKEFILE,
    }
    return Export(files, generated, loop, gains, scenario, dt, golden)


def _plant_name(cfg) -> str:
    return cfg.plant if isinstance(cfg.plant, str) else f"the URDF robot {cfg.plant['urdf']}"


def golden_samples(loop: ClosedLoop, gains, scenario: Scenario, dt: float, samples: int):
    """``samples`` consecutive samples ``(x, ref, u)`` of the sampled-data controller of
    ``loop`` run by :func:`dobjax.simulate` on ``scenario``: the measured state, the reference
    and the command of each sample instant ``t_j = j T`` (``u`` as the plant gets it)."""
    period = loop.part(SampledData).period
    m = round(period / dt)
    horizon = samples * m * dt
    traj = jax.jit(lambda g: Rollout(loop, horizon, dt)(g, scenario, record=SaveTrajectory()))(
        gains
    )
    if bool(traj.diverged):
        raise ExportError(
            f"the golden scenario diverged at t = {float(traj.diverged_at):.4g} s: the gains do "
            "not hold this loop"
        )
    idx = np.arange(samples) * m
    x = np.asarray(traj.x)[idx]
    ref = flat_reference(jax.tree.map(lambda a: np.asarray(a)[idx], traj.reference))
    u = np.asarray(traj.u)[idx]
    return x, ref, u


def golden_csv(x: np.ndarray, ref: np.ndarray, u: np.ndarray) -> str:
    """The golden samples as CSV: a header, then one row per sample, exact (17 digits)."""
    n = u.shape[1]
    head = (
        [f"x{i}" for i in range(2 * n)] + [f"ref{i}" for i in range(3 * n)]
        + [f"u{i}" for i in range(n)]
    )  # fmt: skip
    rows = [",".join(head)]
    for row in np.concatenate([x, ref, u], axis=1):
        rows.append(",".join(format(float(v), ".17g") for v in row))
    return "\n".join(rows) + "\n"


def _params(path, sha, name, cfg, sim, loop, gains, generated: Generated, samples) -> dict:
    described = gainset.describe_gains(name, gains, cfg.plant)
    lim = loop.part(ActuatorLimit)
    return {
        "format": FORMAT,
        "source": {"gain_file": str(path), "sha256": sha},
        "controller": name,
        "plant": cfg.to_dict()["plant"],
        "control_period": float(sim.control_period),
        "control_delay": int(sim.control_delay),
        "discretisation": sim.discretisation,
        "actuator": {
            "limit": None if lim is None else [float(v) for v in lim.limit],
            "anti_windup": bool(cfg.actuator.anti_windup),
        },
        "gains": described["gains"],
        "derived": described.get("derived"),
        "constants": {k: np.asarray(v).tolist() for k, v in generated.constants.items()},
        "state": generated.state_layout,
        "gamma": None if generated.gamma is None else generated.gamma.tolist(),
        "golden": {
            "samples": samples,
            "scenario": f"draw 0 of the gain file's distribution with seed {GOLDEN_SEED}",
            "simulation_dt": float(sim.dt),
            "tolerance": f"|u_C - u_Python| <= {TOLERANCE:g} max(|u_Python|, 1)",
        },
        "step_statements": generated.statements,
        "versions": gainset.versions(),
    }


def check_out(out, force: bool) -> Path:
    """The output folder: refused if it exists and is not empty, unless ``force``."""
    path = io.check_out_path(out)
    if path.exists() and not path.is_dir():
        raise UsageError(f"--out {str(path)!r} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not force:
        raise UsageError(f"--out {str(path)!r} exists and is not empty (use --force to overwrite)")
    return path


def write(export: Export, out: Path) -> list[Path]:
    """Writes the export's files into ``out`` (made if needed), each whole or not at all."""
    made = io.missing_folders(out)
    try:
        io.prepare_out_dir(out)
        return [io.write_text_atomic(out / name, text) for name, text in export.files.items()]
    except BaseException:
        io.remove_empty_folders(made)
        raise


# -- compiling and closing the loop (``--check``, the tests)


def check(export: Export, out: Path, horizon: float = 5.0, cc: str | None = None) -> dict:
    """Compiles ``out``'s C with :data:`CFLAGS`, replays the golden file (``test_golden``) and
    closes the C around dobjax's plant (:func:`closed_loop_difference`). Returns the compile
    command, the replay's line, the closed-loop differences and the object code's size."""
    cc = cc or compiler()
    exe = out / "test_golden"
    cmd = [cc, *CFLAGS, "-o", str(exe), str(out / "test_golden.c"),
           str(out / "dobjax_controller.c"), "-lm"]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    replay = subprocess.run([str(exe), str(out / "golden.csv")], capture_output=True, text=True)
    obj = out / "dobjax_controller.o"
    subprocess.run([cc, *CFLAGS, "-c", "-o", str(obj), str(out / "dobjax_controller.c")],
                   check=True, capture_output=True)  # fmt: skip
    text = _text_size(obj)
    lib = compile_shared(out, cc)
    try:
        diff = closed_loop_difference(export, lib, horizon)
        one = one_step_difference(export, lib)
    finally:
        for p in (lib, obj, exe):
            p.unlink(missing_ok=True)
    return {
        "compile": " ".join(Path(c).name if i == 0 else c for i, c in enumerate(cmd)),
        "replay": replay.stdout.strip().splitlines()[0] if replay.stdout else replay.stderr,
        "replay_passed": replay.returncode == 0,
        "closed_loop": diff,
        "one_step": one,
        "object_text_bytes": text,
        "source_bytes": len(export.files["dobjax_controller.c"].encode()),
    }


def _text_size(obj: Path) -> int | None:
    """The code (text) bytes of an object file (``size``), None where there is no ``size``."""
    tool = shutil.which("size")
    if tool is None:
        return None
    out = subprocess.run([tool, str(obj)], capture_output=True, text=True)
    try:
        return int(out.stdout.splitlines()[1].split()[0])
    except (IndexError, ValueError):
        return None


def compiler() -> str | None:
    """The C compiler: ``cc`` (or ``gcc``, ``clang``) on the PATH, or None."""
    for name in ("cc", "gcc", "clang"):
        found = shutil.which(name)
        if found:
            return found
    return None


def compile_shared(folder: Path, cc: str | None = None) -> Path:
    """Compiles ``folder``'s controller as a shared library (with :data:`CFLAGS`)."""
    cc = cc or compiler()
    lib = folder / "libdobjax_controller.so"
    subprocess.run(
        [cc, *CFLAGS, "-shared", "-fPIC", "-o", str(lib), str(folder / "dobjax_controller.c"),
         "-lm"],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    return lib


class CController:
    """The compiled controller through ``ctypes``: ``init(x0)``, ``step(x, ref) -> u``."""

    def __init__(self, lib_path: Path, axes: int):
        import ctypes

        self._ct = ctypes
        self.lib = ctypes.CDLL(str(lib_path))
        self.lib.dobjax_state_size.restype = ctypes.c_size_t
        self.state = ctypes.create_string_buffer(max(1, self.lib.dobjax_state_size()))
        d = ctypes.POINTER(ctypes.c_double)
        self.lib.dobjax_init.argtypes = [ctypes.c_void_p, d]
        self.lib.dobjax_step.argtypes = [ctypes.c_void_p, d, d, d]
        self.n = axes

    def state_array(self) -> np.ndarray:
        """The C state as doubles, ``c`` then ``pending`` (shares the C's memory)."""
        return np.frombuffer(self.state, dtype=np.float64, count=len(self.state) // 8)

    def _ptr(self, a: np.ndarray):
        return a.ctypes.data_as(self._ct.POINTER(self._ct.c_double))

    def init(self, x0) -> None:
        x0 = np.ascontiguousarray(x0, dtype=np.float64)
        self.lib.dobjax_init(self.state, self._ptr(x0))

    def step(self, x, ref) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float64)
        ref = np.ascontiguousarray(ref, dtype=np.float64)
        u = np.zeros(self.n)
        self.lib.dobjax_step(self.state, self._ptr(x), self._ptr(ref), self._ptr(u))
        return u


def one_step_difference(export: Export, lib_path: Path) -> dict:
    """The C stepped from the Python controller's own state at every golden sample.

    The translated Python step (``generated.step``, jitted) is scanned over the golden
    measurements from ``init(x_0)``, giving its state ``c_j`` before each sample. The C,
    its state set to ``c_j``, must give that sample's command and ``c_{j+1}``: a comparison
    free of the drift a free-running replay accumulates where the controller's own state
    amplifies round-off (the adaptive law). Returns the largest relative differences of the
    command and the next state, and that of the scan's commands from the golden file's (the
    Python controller against itself, compiled twice)."""
    g = export.generated
    x, ref, u_golden = (jnp.asarray(a) for a in export.golden)
    n = u_golden.shape[1]
    nc = len(g.state_layout)
    delay = int(export.loop.part(SampledData).delay)
    pending0 = jnp.zeros(n if delay else 0)

    @jax.jit
    def scan(x, ref):
        def body(carry, xr):
            c, p = carry
            c2, p2, u = g.step(c, p, xr[0], xr[1])
            return (c2, p2), (c, p, u)

        return jax.lax.scan(body, (g.init(x[0]), pending0), (x, ref))[1]

    cs, ps, us = (np.asarray(a) for a in scan(x, ref))
    ctl = CController(lib_path, n)
    state = ctl.state_array()
    du = dc = 0.0
    for j in range(len(us)):
        if nc:
            state[:nc] = cs[j]
        if delay:
            state[nc : nc + n] = ps[j]
        u = ctl.step(np.asarray(x[j]), np.asarray(ref[j]))
        du = max(du, float(np.max(np.abs(u - us[j]) / np.maximum(np.abs(us[j]), 1.0))))
        if nc and j + 1 < len(us):
            nxt = cs[j + 1]
            dc = max(dc, float(np.max(np.abs(state[:nc] - nxt) / np.maximum(np.abs(nxt), 1.0))))
    drift = np.abs(us - np.asarray(u_golden)) / np.maximum(np.abs(np.asarray(u_golden)), 1.0)
    return {
        "samples": len(us),
        "max_input_difference": du,
        "max_state_difference": dc,
        "python_rerun_input_difference": float(drift.max()),
    }


def c_controller(lib_path: Path, axes: int, period: float, dt: float):
    """The compiled C as a :class:`dobjax.controllers.Controller` for :func:`dobjax.simulate`'s
    sampled-data loop (period ``period``, step ``dt``), called through ``jax.experimental.
    io_callback``: at each sample instant (``t`` a whole number of periods) the C's
    ``dobjax_step`` runs on the measurement and the reference, at ``t = 0`` after
    ``dobjax_init``; between samples the rollout's evaluations (whose outputs the hold
    discards) return the last command without calling the C. The C holds the state, the delay
    and the limit itself, so its loop takes ``SampledData(period)`` without a delay."""
    from jax.experimental import io_callback

    from dobjax.controllers import Controller, ControlOutput
    from dobjax.controllers.base import stateless_init
    from dobjax.fastmath import stack

    ctl = CController(lib_path, axes)
    m = round(period / dt)
    last = np.zeros(axes)

    def host(t, x, ref):
        k = round(float(t) / dt)
        if k % m == 0:
            if k == 0:
                ctl.init(np.asarray(x))
            last[:] = ctl.step(np.asarray(x), np.asarray(ref))
        return last.copy()

    def step(gains, state, t, x, r):
        del gains
        ref = jnp.stack([r.q, r.dq, r.ddq], axis=-1).reshape(-1)
        shape = jax.ShapeDtypeStruct((axes,), jnp.float64)
        u = io_callback(host, shape, jnp.asarray(t, jnp.float64), stack(list(x)), ref,
                        ordered=True)  # fmt: skip
        return ControlOutput(u=u, state_dot=state, estimate=())

    return Controller(stateless_init, step)


def closed_loop_difference(export: Export, lib_path: Path, horizon: float = 5.0) -> dict:
    """The C controller closed around dobjax's own plant against :func:`dobjax.simulate` of the
    Python controller on the same :class:`~dobjax.loop.SampledData` loop: ``horizon`` seconds
    of the golden scenario, the plant, its integrator, the reference and the disturbance
    those of the one rollout (:func:`c_controller`), so only the controller differs. Returns
    the largest differences of the state and of the plant's input over the samples, each
    relative to ``max(|value|, 1)`` of the Python run."""
    loop, scenario, dt = export.loop, export.scenario, export.dt
    sampled = loop.part(SampledData)
    run = jax.jit(
        lambda lp, g: Rollout(lp, horizon, dt)(g, scenario, record=SaveTrajectory()),
        static_argnums=0,
    )  # fmt: skip
    python = run(loop, export.gains)
    c_loop = ClosedLoop(
        c_controller(lib_path, loop.plant.dof, sampled.period, dt), loop.plant,
        (*(p for p in loop.parts if not isinstance(p, SampledData)), SampledData(sampled.period)),
    )  # fmt: skip
    c_run = run(c_loop, export.gains)
    x_py, x_c = np.asarray(python.x), np.asarray(c_run.x)
    u_py, u_c = np.asarray(python.u), np.asarray(c_run.u)
    dx = np.abs(x_c - x_py) / np.maximum(np.abs(x_py), 1.0)
    du = np.abs(u_c - u_py) / np.maximum(np.abs(u_py), 1.0)
    return {
        "horizon": horizon,
        "max_state_difference": float(dx.max()),
        "max_input_difference": float(du.max()),
        "diverged": bool(python.diverged) or bool(c_run.diverged),
    }


TEST_GOLDEN_C = r"""/* test_golden.c: replays golden.csv through the generated controller
 * (make test).
 * Each row is one sample (x, ref, u) of the Python sampled-data controller; the C
 * controller, initialised at the first row's x, must give each row's u to 1e-9 relative:
 * |u_C - u| <= 1e-9 max(|u|, 1). Exit status 0 when every sample passes. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "dobjax_controller.h"

#define N DOBJAX_AXES
#define COLUMNS (2 * N + 3 * N + N)

static int read_row(FILE *f, double *row)
{
    static char line[65536];
    char *p, *end;
    int i;
    if (!fgets(line, sizeof line, f))
        return 0;
    p = line;
    for (i = 0; i < COLUMNS; i++) {
        row[i] = strtod(p, &end);
        if (end == p)
            return -1;
        p = end;
        if (*p == ',')
            p++;
    }
    return 1;
}

int main(int argc, char **argv)
{
    const char *path = argc > 1 ? argv[1] : "golden.csv";
    FILE *f = fopen(path, "r");
    char header[65536];
    double row[COLUMNS], u[N], worst = 0.0;
    long samples = 0, worst_at = -1;
    int status, i;
    dobjax_state s;
    if (!f) {
        fprintf(stderr, "test_golden: cannot open %s\n", path);
        return 2;
    }
    if (!fgets(header, sizeof header, f)) {
        fprintf(stderr, "test_golden: %s is empty\n", path);
        return 2;
    }
    while ((status = read_row(f, row)) == 1) {
        if (samples == 0)
            dobjax_init(&s, row);
        dobjax_step(&s, row, row + 2 * N, u);
        for (i = 0; i < N; i++) {
            double want = row[5 * N + i];
            double err = fabs(u[i] - want) / fmax(fabs(want), 1.0);
            if (!(err <= worst)) {
                worst = err;
                worst_at = samples;
            }
        }
        samples++;
    }
    fclose(f);
    if (status < 0 || samples == 0) {
        fprintf(stderr, "test_golden: %s: malformed row %ld\n", path, samples + 1);
        return 2;
    }
    printf("golden replay: %ld samples, largest relative difference %.3g (sample %ld)\n",
           samples, worst, worst_at);
    if (!(worst <= 1e-9)) {
        printf("FAIL: beyond 1e-9\n");
        return 1;
    }
    printf("PASS\n");
    return 0;
}
"""

MAKEFILE = """# Builds and tests the generated controller:
# `make test` replays golden.csv through it.
CC ?= cc
CFLAGS ?= -std=c99 -Wall -Wextra -Werror -pedantic -O2 -ffp-contract=off

test: test_golden
\t./test_golden golden.csv

test_golden: test_golden.c dobjax_controller.c dobjax_controller.h
\t$(CC) $(CFLAGS) -o $@ test_golden.c dobjax_controller.c -lm

dobjax_controller.o: dobjax_controller.c dobjax_controller.h
\t$(CC) $(CFLAGS) -c dobjax_controller.c

clean:
\trm -f test_golden dobjax_controller.o

.PHONY: test clean
"""
