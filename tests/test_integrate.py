"""Tests of dobjax.integrate: measured orders of convergence, pytree states, the aux convention."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SETUPS, fixed_step_solver

from dobjax import integrate, paper

ORDERS = {"euler": 1.0, "heun": 2.0, "rk4": 4.0}

# A smooth, nonlinear, non-autonomous test problem with a pytree state and a known solution:
#   y' = y (1 - y)        (logistic, per entry)   y(t) = 1 / (1 + (1/y0 - 1) e^{-t})
#   z' = cos(t) z         (scalar)                z(t) = z0 exp(sin t)
Y0 = jnp.array([0.1, 0.7])
Z0 = jnp.asarray(2.0)
T_END = 2.0


def field(t, s):
    y, (z,) = s["y"], s["z"]
    return {"y": y * (1.0 - y), "z": (jnp.cos(t) * z,)}, {"t": t, "y": y}


def exact(t):
    y = 1.0 / (1.0 + (1.0 / Y0 - 1.0) * jnp.exp(-t))
    return {"y": y, "z": (Z0 * jnp.exp(jnp.sin(t)),)}


def error_of(s, ref):
    diffs = jax.tree.map(lambda a, b: jnp.max(jnp.abs(a - b)), s, ref)
    return float(max(jax.tree.leaves(diffs)))


@jax.jit
def _solve_all(dt, n):
    def run(step):
        return jax.lax.fori_loop(
            0, n, lambda k, s: step(field, k * dt, s, dt)[0], {"y": Y0, "z": (Z0,)}
        )

    return {name: run(step) for name, step in integrate.INTEGRATORS.items()}


def fitted_order(dts, errs):
    return float(np.polyfit(np.log(dts), np.log(errs), 1)[0])


@pytest.fixture(scope="module")
def problem_errors():
    ns = [20, 40, 80, 160, 320]
    errs = {name: [] for name in ORDERS}
    ref = exact(T_END)
    for n in ns:
        out = _solve_all(T_END / n, n)
        for name in ORDERS:
            errs[name].append(error_of(out[name], ref))
    return np.array([T_END / n for n in ns]), errs


@pytest.mark.parametrize("name", list(ORDERS))
def test_order_on_smooth_ode(name, problem_errors):
    dts, errs = problem_errors
    errs = np.array(errs[name])
    assert np.all(errs > 1e-14), errs  # still above round-off: the slope is meaningful
    order = fitted_order(dts, errs)
    print(name, "order", order, "errors", errs)
    assert abs(order - ORDERS[name]) < 0.3, (name, order, errs)
    assert np.all(np.diff(errs) < 0)


def test_steps_return_aux_of_first_stage_and_keep_structure():
    s0 = {"y": Y0, "z": (Z0,)}
    for step in integrate.INTEGRATORS.values():
        s1, aux = step(field, 0.3, s0, 0.01)
        assert jax.tree.structure(s1) == jax.tree.structure(s0)
        assert float(aux["t"]) == 0.3
        np.testing.assert_array_equal(aux["y"], Y0)


def test_one_step_formulas():
    """One step on y' = lambda y reproduces the stability polynomials of the three methods."""
    lam, dt = -1.7, 0.1
    z = lam * dt
    polys = {
        "euler": 1 + z,
        "heun": 1 + z + z**2 / 2,
        "rk4": 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24,
    }
    for name, step in integrate.INTEGRATORS.items():
        y1, _ = step(lambda t, y: (lam * y, None), 0.0, jnp.asarray(1.0), dt)
        np.testing.assert_allclose(float(y1), polys[name], rtol=1e-15)
    # Non-autonomous: y' = t integrates t^3/3 exactly for heun (trapezoid) and rk4 (Simpson)
    # only up to their degree; y' = 3 t^2 is exact for rk4 (Simpson is exact for cubics).
    for name in ("rk4",):
        y1, _ = integrate.INTEGRATORS[name](lambda t, y: (3 * t**2, None), 0.5, 0.0, 0.2)
        np.testing.assert_allclose(float(y1), 0.7**3 - 0.5**3, rtol=1e-14)
    y1, _ = integrate.heun(lambda t, y: (2 * t, None), 0.5, 0.0, 0.2)
    np.testing.assert_allclose(float(y1), 0.7**2 - 0.5**2, rtol=1e-14)


@pytest.mark.parametrize("name", list(ORDERS))
def test_the_rolled_stages_are_the_unrolled_step(name):
    """``explicit_rk_rolled`` (the stages after the first in one scan) is ``explicit_rk`` to
    rounding, with the first stage's aux, for each method, and so are their gradients."""
    tableau = integrate.TABLEAUS[name]
    s0 = {"y": Y0, "z": (Z0,)}
    nodes = jnp.asarray(tableau.nodes[1:])

    def unrolled(s, dt):
        return integrate.explicit_rk(tableau, lambda i, t_, y_: field(t_, y_), 0.3, s, dt)

    def rolled(s, dt):
        return integrate.explicit_rk_rolled(
            tableau, field, lambda t_, y_, x: field(t_, y_)[0], 0.3, s, dt, nodes
        )

    for dt in (0.01, 0.3):
        a, aux_a = jax.jit(unrolled)(s0, dt)
        b, aux_b = jax.jit(rolled)(s0, dt)
        for u, v in zip(jax.tree.leaves((a, aux_a)), jax.tree.leaves((b, aux_b)), strict=True):
            np.testing.assert_allclose(v, u, rtol=1e-15, atol=1e-16)
    grad = {f.__name__: jax.jit(jax.grad(lambda y, f=f: f({"y": y, "z": (Z0,)}, 0.2)[0]["z"][0]))
            for f in (unrolled, rolled)}  # fmt: skip
    np.testing.assert_allclose(grad["rolled"](Y0), grad["unrolled"](Y0), rtol=1e-14)


# ----------------------------------------------------------------------------- DOB closed loop

DOB_HORIZON = 0.5


@pytest.fixture(scope="module")
def dob_closed_loop_errors():
    setup = SETUPS["dob"]
    sc = paper.scenario()
    ref_solver = fixed_step_solver(setup.controller, "rk4")
    n_ref = 16000
    ref = ref_solver(setup.gains, sc, DOB_HORIZON / n_ref, n_ref)
    steps = {
        "euler": [1000, 2000, 4000, 8000],
        "heun": [250, 500, 1000, 2000],
        "rk4": [50, 100, 200, 400],
    }
    out = {}
    for name, ns in steps.items():
        solver = fixed_step_solver(setup.controller, name)
        errs = []
        for n in ns:
            y = solver(setup.gains, sc, DOB_HORIZON / n, n)
            errs.append(error_of(y, ref))
        out[name] = (np.array([DOB_HORIZON / n for n in ns]), np.array(errs))
    return out


@pytest.mark.expensive
@pytest.mark.parametrize("name", list(ORDERS))
def test_order_on_dob_closed_loop(name, dob_closed_loop_errors):
    dts, errs = dob_closed_loop_errors[name]
    assert np.all(np.isfinite(errs))
    order = fitted_order(dts, errs)
    print(name, "order", order, "errors", errs)
    assert abs(order - ORDERS[name]) < 0.3, (name, order, errs)
