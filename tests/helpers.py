"""Shared helpers of the test suite: an independent numpy arm model, scenarios, fixed-step loops.

Nothing here reuses the code under test except where a test says so: the numpy arm model is
written from the paper's implicit form (docs/conventions.md#arm-model), and the fixed-step loop
only uses the integrator steps and the closed-loop vector field that the tests check separately.
The environment of the suite's subprocesses (:func:`cli_env`) and the command line as one
(:func:`run_cli`) are here too, so that every test starts a process the same way.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dobjax import integrate, paper, rollout
from dobjax.scenario import Disturbance, initial_state, reference_at
from dobjax.simulation import closed_loop

#: The repository's root folder.
ROOT = Path(__file__).resolve().parents[1]

#: ``dobjax`` as a process: this interpreter running :mod:`tuning.cli`.
DOBJAX = (sys.executable, "-m", "tuning.cli")


def cli_env(devices: int | None = None, **variables) -> dict[str, str]:
    """The environment of a test's subprocess: this process's, with the repository first on
    ``PYTHONPATH`` (the subprocess imports this checkout from any folder), and this process's
    ``XLA_FLAGS`` (the suite's XLA option, ``conftest.py``) without a forced device count.

    ``devices`` puts JAX on the CPU with that many devices (``JAX_PLATFORMS`` and a device
    count in ``XLA_FLAGS``, which must be set before the subprocess imports JAX); each keyword
    sets that variable, and a value of ``None`` removes it. JAX's persistent compilation cache
    of the session (``conftest.py``) is inherited.
    """
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    count = "--xla_force_host_platform_device_count"
    flags = [f for f in env.pop("XLA_FLAGS", "").split() if not f.startswith(count)]
    if devices is not None:
        env["JAX_PLATFORMS"] = "cpu"
        flags.append(f"{count}={devices}")
    if flags:
        env["XLA_FLAGS"] = " ".join(flags)
    for name, value in variables.items():
        if value is None:
            env.pop(name, None)
        else:
            env[name] = str(value)
    return env


def run_cli(*args, cwd=None, env=None, timeout=600) -> subprocess.CompletedProcess:
    """``dobjax ARGS`` as a subprocess in ``cwd`` (the repository by default) with
    :func:`cli_env`'s environment unless ``env`` is given; its exit code and text output."""
    return subprocess.run(
        [*DOBJAX, *map(str, args)],
        capture_output=True,
        text=True,
        cwd=ROOT if cwd is None else cwd,
        env=cli_env() if env is None else env,
        timeout=timeout,
    )


#: The tiny job of the command-line tests: 20 steps, batches of one, one step of each tuner, two
#: evaluation scenarios (a run that passes validation takes seconds).
TINY = {
    "simulation": {"horizon": 0.02},
    "training": {"batch": 1, "heldout_batch": 1},
    "optimizer": {"steps": 1, "checkpoint_every": 1},
    "lbfgs": {"iterations": 1},
    "cmaes": {"popsize": 2},
    "evaluation": {"scenarios": 2},
}

#: The small objective of the tuner's tests: the default job on 300 steps and a batch of 2.
SMALL = {"simulation": {"horizon": 0.3, "dt": 1e-3}, "training": {"batch": 2}}


class CompiledObjective(NamedTuple):
    cfg: Any
    obj: Any  # tuning.objective.Objective
    z0: Any  # the paper's DOB gains as the tuner's variables
    scenarios: Any  # the batch of PRNGKey(0)
    loss: Any  # jit(obj.batch_loss)
    value_and_grad: Any  # jit(value_and_grad(obj.batch_loss, has_aux=True))


@functools.cache
def small_objective() -> CompiledObjective:
    """The objective of :data:`SMALL` with its jitted loss and gradient, built once per process
    so that the test files on one worker share their compiled programs."""
    from tuning import config
    from tuning import parameterisation as pz
    from tuning.problem import Problem

    cfg = config.load(overrides=SMALL)
    obj = Problem.of(cfg)
    return CompiledObjective(
        cfg,
        obj,
        obj.param.from_gains(pz.paper_gains("dob")),
        obj.sample(jax.random.PRNGKey(0)),
        jax.jit(obj.batch_loss),
        jax.jit(jax.value_and_grad(obj.batch_loss, has_aux=True)),
    )


#: One set of the paper's controllers for the whole suite, so that jitted rollouts are shared
#: between test modules (compilation dominates the suite's time).
SETUPS = paper.setups()

PARAM_NAMES = ("M", "alpha_m", "alpha_s", "alpha_f", "k_m", "k_s", "k_f", "g")


def np_arm_accel(p, x, u, d):
    """``[phi'', l'']`` of the arm from the paper's implicit form, in numpy.

    ``M l^2 / alpha_m (phi'' + a1 phi' + a2 phi + g/l sin phi + d1) = u1`` and
    ``M / k_m (l'' + a3 l' + a4 l - g cos phi + d2) = u2``, with ``a1 = alpha_f/(M l^2) + 2 l'/l``,
    ``a2 = alpha_s/(M l^2)``, ``a3 = k_f/M``, ``a4 = k_s/M - phi'^2``; ``p`` is a dict or an
    object with those attributes.
    """
    get = p.__getitem__ if isinstance(p, dict) else functools.partial(getattr, p)
    M, am, as_, af, km, ks, kf, g = (float(np.asarray(get(n))) for n in PARAM_NAMES)
    phi, dphi, l, dl = (float(v) for v in x)
    a1 = af / (M * l * l) + 2.0 * dl / l
    a2 = as_ / (M * l * l)
    a3 = kf / M
    a4 = ks / M - dphi * dphi
    ddphi = u[0] * am / (M * l * l) - a1 * dphi - a2 * phi - g / l * np.sin(phi) - d[0]
    ddl = u[1] * km / M - a3 * dl - a4 * l + g * np.cos(phi) - d[1]
    return np.array([ddphi, ddl])


def np_arm_scale(p, x, u, d):
    """Sum of the absolute values of the terms of :func:`np_arm_accel`: a scale for rel. errors."""
    get = p.__getitem__ if isinstance(p, dict) else functools.partial(getattr, p)
    M, am, as_, af, km, ks, kf, g = (float(np.asarray(get(n))) for n in PARAM_NAMES)
    phi, dphi, l, dl = (float(v) for v in x)
    s_phi = (
        abs(u[0] * am / (M * l * l))
        + abs(af / (M * l * l) * dphi)
        + abs(2.0 * dl / l * dphi)
        + abs(as_ / (M * l * l) * phi)
        + abs(g / l * np.sin(phi))
        + abs(d[0])
    )
    s_l = (
        abs(u[1] * km / M)
        + abs(kf / M * dl)
        + abs(ks / M * l)
        + abs(dphi * dphi * l)
        + abs(g * np.cos(phi))
        + abs(d[1])
    )
    return np.array([s_phi, s_l])


def disturbance(bias=(0.0, 0.0), amplitude=None, frequency=None, phase=None):
    """A :class:`Disturbance`; without harmonics, one zero-amplitude harmonic per axis."""
    if amplitude is None:
        amplitude = np.zeros((2, 1))
        frequency = np.ones((2, 1))
        phase = np.zeros((2, 1))
    amplitude = np.asarray(amplitude, float)
    frequency = np.ones_like(amplitude) if frequency is None else np.asarray(frequency, float)
    phase = np.zeros_like(amplitude) if phase is None else np.asarray(phase, float)
    return Disturbance(
        bias=jnp.asarray(bias, float),
        amplitude=jnp.asarray(amplitude),
        frequency=jnp.asarray(frequency),
        phase=jnp.asarray(phase),
    )


def scenario(params=paper.TRUE_PARAMS, bias=None, sinusoids=True, initial_offset=None):
    """The paper's scenario, optionally on other params, with a constant bias, without sines."""
    sc = paper.scenario(params)
    if not sinusoids:
        sc = sc._replace(disturbance=disturbance(bias if bias is not None else (0.0, 0.0)))
    elif bias is not None:
        sc = sc._replace(disturbance=sc.disturbance._replace(bias=jnp.asarray(bias, float)))
    if initial_offset is not None:
        sc = sc._replace(initial_offset=jnp.asarray(initial_offset, float))
    return sc


def jitted_rollout(controller, horizon, dt, **kw):
    """``jit(rollout)`` as a function of ``(gains, scenario)``; a controller may be given by its
    name in :data:`SETUPS`. Cached, so each configuration compiles once per session."""
    if isinstance(controller, str):
        controller = SETUPS[controller].controller
    return _jitted_rollout(controller, horizon, dt, tuple(sorted(kw.items())))


@functools.cache
def _jitted_rollout(controller, horizon, dt, kw):
    kw = dict(kw)
    return jax.jit(lambda gains, sc: rollout(controller, gains, sc, horizon=horizon, dt=dt, **kw))


def run(name, sc, horizon, dt, **kw):
    """The rollout of the setup ``name`` of :data:`SETUPS` with its paper gains."""
    return jitted_rollout(name, horizon, dt, **kw)(SETUPS[name].gains, sc)


def fixed_step_solver(controller, integrator="rk4"):
    """A jitted ``(gains, scenario, dt, n) -> y_n`` of the closed loop (traced dt and n).

    A ``lax.fori_loop`` over the integrator step, independent of :func:`dobjax.rollout`'s scan,
    so that one compilation serves every step size.
    """
    return _fixed_step_solver(controller, integrator)


@functools.cache
def _fixed_step_solver(controller, integrator):
    step = integrate.INTEGRATORS[integrator]

    @jax.jit
    def solve(gains, sc, dt, n):
        f = closed_loop(controller, gains, sc)
        x0 = initial_state(sc)
        c0 = controller.init(gains, 0.0, x0, reference_at(sc.reference, 0.0))

        def body(k, y):
            return step(f, k * dt, y, dt)[0]

        return jax.lax.fori_loop(0, n, body, (x0, c0))

    return solve


def rel_err(a, b):
    """max |a - b| / max |b| over all leaves."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))
