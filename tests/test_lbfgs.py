"""tuning.methods.lbfgs on small problems in numpy: convergence, feasibility inside the line search,
clean ends (stall, failed search, non-finite values) and batched starts.

The driver takes plain functions of a stack of points, so these tests need no rollout; the
tuner's programs are exercised end to end in test_tune_cli.py.
"""

import numpy as np
import pytest

from tuning.methods import lbfgs

SETTINGS = lbfgs.Settings(iterations=200, first_step=0.1, stall_tol=1e-12, grad_tol=1e-9)


def rosenbrock(x):
    a, b = x
    f = (1 - a) ** 2 + 100 * (b - a * a) ** 2
    g = np.array([-2 * (1 - a) - 400 * a * (b - a * a), 200 * (b - a * a)])
    return f, g


def problem(f_and_g, constraints=None, *, log=None):
    """``(constraint_fn, evaluate_fn)`` of a stack of points; ``constraints(x) -> (c, J)``
    (default: one constraint that always holds). ``log`` collects every point rolled out."""

    def con(x):
        if constraints is None:
            return np.ones(1), np.zeros((1, x.size))
        return constraints(x)

    def constraint_fn(X):
        cs = [con(x) for x in X]
        return np.stack([c for c, _ in cs]), np.stack([j for _, j in cs])

    def evaluate_fn(X):
        out = []
        for x in X:
            if log is not None:
                log.append(np.array(x))
            f, g = f_and_g(x)
            out.append(lbfgs.Evaluation(float(f), np.asarray(g, float), 0, np.zeros(2)))
        return out

    return constraint_fn, evaluate_fn


def run(x0s, f_and_g, constraints=None, settings=SETTINGS, log=None):
    constraint_fn, evaluate_fn = problem(f_and_g, constraints, log=log)
    X = np.asarray(x0s, float)
    C, J = constraint_fn(X)
    starts = [
        lbfgs.new_start(x, ev, c, j, settings)
        for x, ev, c, j in zip(X, evaluate_fn(X), C, J, strict=True)
    ]
    history = []
    while any(st.reason is None for st in starts):
        starts, rows = lbfgs.run_iteration(starts, settings, constraint_fn, evaluate_fn)
        history.append(rows)
    return starts, history


def test_two_loop_is_the_bfgs_inverse_hessian():
    """With pairs from a quadratic, H y_i = s_i for the newest pair (the secant equation)."""
    rng = np.random.default_rng(0)
    A = rng.standard_normal((5, 5))
    A = A @ A.T + 5 * np.eye(5)
    S = rng.standard_normal((3, 5))
    Y = S @ A
    for i in range(3):
        np.testing.assert_allclose(
            lbfgs._two_loop(Y[i], S[: i + 1], Y[: i + 1], i + 1), S[i], rtol=1e-10
        )


def test_rosenbrock_converges():
    (st,), _ = run([[-1.2, 1.0]], rosenbrock)
    assert st.reason in ("grad_tol", "stalled")
    np.testing.assert_allclose(st.x, [1.0, 1.0], atol=1e-6)
    assert st.evaluations < 150


def test_the_line_search_never_rolls_out_an_infeasible_point():
    """Minimise |x - (2, 2)|^2 subject to x1 <= 1, starting next to the bound: every point
    rolled out satisfies the constraint, and the run ends on the constrained minimum."""

    def f_and_g(x):
        return float(np.sum((x - 2.0) ** 2)), 2.0 * (x - 2.0)

    def bound(x):
        return np.array([1.0 - x[0]]), np.array([[-1.0, 0.0]])

    log = []
    (st,), history = run([[0.8, 0.0]], f_and_g, bound, log=log)
    assert log and all(x[0] < 1.0 for x in log)
    assert st.x[0] < 1.0 and st.c.min() > 0
    np.testing.assert_allclose(st.x, [1.0, 2.0], atol=5e-3)
    assert st.infeasible > 0  # the search did meet the bound, and rejected what lay beyond
    assert all(r["slack"] > 0 for (r,) in history)


def test_a_curved_bound_is_followed():
    """Minimise x2 on the disc |x| <= 1 (the minimum (0, -1) lies on the curved boundary)."""

    def f_and_g(x):
        return float(x[1]), np.array([0.0, 1.0])

    def disc(x):
        return np.array([1.0 - x @ x]), -2.0 * x[None]

    log = []
    (st,), _ = run([[0.6, 0.0]], f_and_g, disc, log=log)
    assert all(x @ x < 1.0 for x in log)
    np.testing.assert_allclose(st.x, [0.0, -1.0], atol=0.05)


def test_a_non_finite_evaluation_bounds_the_step():
    """NaN beyond x = 1.5 (no constraint says so): the run stays where values are finite."""

    def f_and_g(x):
        if x[0] > 1.5:
            return np.nan, np.full(2, np.nan)
        return float(np.sum((x - 2.0) ** 2)), 2.0 * (x - 2.0)

    (st,), history = run([[0.0, 0.0]], f_and_g, settings=SETTINGS._replace(iterations=50))
    assert np.isfinite(st.f) and st.x[0] <= 1.5
    assert all(np.isfinite(r["cost"]) for (r,) in history)
    assert st.reason in lbfgs.REASONS


def test_a_stall_ends_the_run():
    settings = SETTINGS._replace(stall_tol=1e-3, stall_iterations=3, grad_tol=0.0)

    def flat(x):  # a plateau with a tiny slope: progress exists but is negligible
        return 1.0 + 1e-9 * x[0], np.array([1e-9, 0.0])

    (st,), history = run([[0.0, 0.0]], flat, settings=settings)
    assert st.reason == "stalled"
    assert len(history) <= 4


def test_a_wrong_gradient_ends_in_a_failed_search():
    """A gradient of the wrong sign: no trial decreases the cost, from the memory or from a
    fresh one, and the run ends with the start as its best point."""

    def lying(x):
        return float(x @ x), -2.0 * x

    (st,), history = run([[1.0, 1.0]], lying)
    assert st.reason == "line_search_failed"
    np.testing.assert_array_equal(st.x, [1.0, 1.0])
    assert history[-1][0]["reason"] == "line_search_failed"


def test_starts_in_a_batch_are_the_starts_alone():
    """Two starts run in lock step end exactly where each ends alone."""
    x0s = [[-1.2, 1.0], [0.5, -0.5]]
    together, _ = run(x0s, rosenbrock)
    for x0, st in zip(x0s, together, strict=True):
        (alone,), _ = run([x0], rosenbrock)
        np.testing.assert_array_equal(st.x, alone.x)
        assert st.evaluations == alone.evaluations


@pytest.mark.parametrize("c", [[5e-3, 1.0], [1e-4, 1.0], [5e-3, 5e-3]])
def test_direction_keeps_the_nearly_active_constraints(c):
    """The step satisfies the linearised constraints ``J d >= min(c, target) - c`` of every
    constraint below ``active``, and it is a descent direction."""
    rng = np.random.default_rng(1)
    g = rng.standard_normal(3)
    J = rng.standard_normal((2, 3))
    c = np.asarray(c)
    d, pg = lbfgs.direction(g, lambda v: v, c, J, active=1e-2, target=2e-3)
    near = c < 1e-2
    rhs = np.minimum(c, 2e-3) - c
    assert np.all(J[near] @ d >= rhs[near] - 1e-12)
    assert g @ d < 0
    assert np.linalg.norm(pg) <= np.linalg.norm(g) + 1e-12


def test_the_direction_survives_dependent_constraints():
    """Linearly dependent constraint rows (a goal and a structural constraint with parallel
    gradients, as four starts of the goals' tune met) make the active-set loop cycle until its
    budget ends, right after a constraint left the working set: the projected gradient is still
    that of the working set the step was formed on (it once raised a shape mismatch)."""
    rng = np.random.default_rng(0)
    for _ in range(3000):
        n, m = int(rng.integers(2, 5)), int(rng.integers(2, 6))
        J = rng.standard_normal((m, n))
        if rng.random() < 0.5:
            J[1] = J[0] * rng.choice([1.0, -1.0, 2.0])
        if rng.random() < 0.3:
            J[2 % m] = J[0] + J[1]
        g = rng.standard_normal(n)
        scale = rng.uniform(0.1, 10.0)
        c = rng.uniform(-0.1, 0.1, m)
        d, pg = lbfgs.direction(g, lambda v, s=scale: s * v, c, J, active=np.inf, target=2e-3)
        assert d.shape == pg.shape == (n,)
        assert np.all(np.isfinite(d)) and np.all(np.isfinite(pg))


def test_the_direction_turns_away_from_a_far_constraint_it_would_cross():
    """A constraint far from its bound (slack 1) that the first step along ``-g`` would cross
    (it falls by 20 per unit of ``x0``) enters the step's model: the first trial is the model's
    step, feasible, of length at most ``first_step``, sliding along the linearised bound."""

    def quadratic(x):
        return 0.5 * float(np.sum((x - 1.0) ** 2)), x - 1.0

    def wall(x):
        return np.array([1.0 - 20.0 * x[0]]), np.array([[-20.0, 0.0]])

    log = []
    settings = SETTINGS._replace(iterations=1)
    _, history = run([[0.0, 0.0]], quadratic, wall, settings=settings, log=log)
    first = log[1]  # log[0] is the start; a first trial outside would not be rolled out
    # the full step of the model (t = 1), on the linearised bound: along -g the step of length
    # first_step would have crossed it (c = 1 - 20 * 0.0707 < 0)
    assert wall(first)[0][0] == pytest.approx(settings.target, rel=1e-9)
    assert np.linalg.norm(first) <= settings.first_step * (1 + 1e-12)
    assert first[1] > first[0]  # the free coordinate takes the rest of the step
    assert all(wall(x)[0][0] > 0 for x in log)
    assert history[0][0]["cost"] < quadratic(np.zeros(2))[0]


@pytest.mark.expensive
def test_the_tuner_next_to_the_pole_bound_rolls_out_only_feasible_gains(tmp_path, monkeypatch):
    """``tune`` from the paper's DOB gains under a pole bound just above their fastest pole
    (20 1/s): every point the tuner rolls out, and the point it returns, keeps the bound."""
    import jax.numpy as jnp
    from jax.flatten_util import ravel_pytree

    from tuning import config, tune
    from tuning import parameterisation as pz

    cfg = config.load(overrides={
        "simulation": {"horizon": 0.3}, "training": {"batch": 2, "heldout_batch": 2},
        "lbfgs": {"iterations": 4}, "constraints": {"max_pole": 20.05},
    })  # fmt: skip
    param = pz.for_controller("dob")
    z0 = param.from_gains(pz.paper_gains("dob"))
    _, unravel = ravel_pytree(z0)
    rolled = []
    real = lbfgs.run_iteration

    def recording(starts, settings, constraint_fn, evaluate_fn):
        def evaluate(X):
            rolled.extend(np.asarray(X))
            return evaluate_fn(X)

        return real(starts, settings, constraint_fn, evaluate)

    monkeypatch.setattr(lbfgs, "run_iteration", recording)
    doc = tune.tune(cfg, out=tmp_path / "t.json")
    assert rolled

    def slack(x):
        return float(pz.slack(param, unravel(jnp.asarray(x)), max_pole=20.05, min_margin=0.05))

    assert all(slack(x) > 0 for x in rolled)
    z = type(z0)(**{k: jnp.asarray(v) for k, v in doc["variables"].items()})
    assert float(param.fastest_pole(z)) < 20.05
    rows = doc["history"]["per_step"]
    assert rows and all(r["slack"] > 0 for r in rows)
    assert doc["history"]["final_cost"] <= doc["history"]["initial_cost"]


def test_no_iterations_return_the_start():
    (st,), history = run([[-1.2, 1.0]], rosenbrock, settings=SETTINGS._replace(iterations=0))
    assert history == [] and st.reason == "iterations"
    np.testing.assert_array_equal(st.x, [-1.2, 1.0])
