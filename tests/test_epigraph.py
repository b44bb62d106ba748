"""tuning.methods.epigraph: the minimax QP against scipy, the method on minimax problems whose
answer is known (in numpy, no rollout), its checkpoint round trip, and the tuner end to end on a
tiny config (``optimizer.method: "epigraph"``, ``objective.aggregate: "max"``)."""

import numpy as np
import pytest

from tuning.methods import epigraph
from tuning.methods.lbfgs import Settings

scipy_optimize = pytest.importorskip("scipy.optimize")

SETTINGS = Settings(iterations=100, first_step=0.1, stall_tol=1e-14, stall_iterations=5)


def _scipy_qp(logs, grads, c, A, B, r):
    """The QP in its primal form, ``(d, t)``, by SLSQP."""
    n = grads.shape[1]

    def f(v):
        d, t = v[:n], v[n]
        return t + 0.5 * d @ B @ d

    cons = [{"type": "ineq", "fun": lambda v, i=i: v[n] - logs[i] - grads[i] @ v[:n]}
            for i in range(logs.size)]  # fmt: skip
    cons += [{"type": "ineq", "fun": lambda v, j=j: c[j] + A[j] @ v[:n] - r[j]}
             for j in range(c.size)]  # fmt: skip
    v0 = np.concatenate([np.zeros(n), [np.max(logs)]])
    res = scipy_optimize.minimize(f, v0, constraints=cons, method="SLSQP",
                                  options={"ftol": 1e-14, "maxiter": 500})  # fmt: skip
    assert res.success
    return res.x[:n], res.fun


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_qp_matches_scipy(seed):
    rng = np.random.default_rng(seed)
    n, k, m = 4, 6, 3
    logs = rng.normal(size=k)
    grads = rng.normal(size=(k, n))
    M = rng.normal(size=(n, n))
    B = M @ M.T + n * np.eye(n)
    c = rng.uniform(0.01, 1.0, size=m)
    A = rng.normal(size=(m, n))
    r = np.full(m, 0.002)
    qp = epigraph.solve_qp(logs, grads, c, A, B, r=r)
    assert qp is not None
    d_ref, f_ref = _scipy_qp(logs, grads, c, A, B, r)
    np.testing.assert_allclose(qp.d, d_ref, atol=1e-6)
    assert qp.model + 0.5 * qp.d @ B @ qp.d == pytest.approx(f_ref, abs=1e-8)
    assert np.isclose(qp.lam.sum(), 1.0) and np.all(qp.lam >= 0) and np.all(qp.mu >= 0)
    assert np.all(c + A @ qp.d >= r - 1e-8)


def _enclosing(points, constraint=None, *, log=None):
    """``J_i(x) = |x - a_i|^2 + 1``: the minimax point is the centre of the smallest ball
    around the points ``a_i``. ``constraint`` is ``(a, b)`` for ``a.x <= b``, kept as
    ``c = b - a.x >= 0``."""

    def evaluate_fn(x):
        if log is not None:
            log.append(np.array(x))
        diff = x[None, :] - points
        J = np.sum(diff**2, axis=1) + 1.0
        return epigraph.ScenarioEvaluation(J, 2 * diff, np.zeros(len(points), bool), np.zeros(2))

    def constraint_fn(x):
        if constraint is None:
            return np.ones(1), np.zeros((1, x.size))
        a, b = constraint
        return np.array([b - a @ x]), -a[None, :]

    return constraint_fn, evaluate_fn


def _run(constraint_fn, evaluate_fn, x0, settings=SETTINGS):
    c, A = constraint_fn(x0)
    st = epigraph.new_start(x0, evaluate_fn(x0), c, A, settings)
    while st.reason is None:
        st, row = epigraph.iterate(st, settings, constraint_fn, evaluate_fn)
    return st, row


def test_smallest_enclosing_circle():
    # three points of an acute triangle: the circumcentre, radius^2 + 1 = 1 + 25/16 * ...
    pts = np.array([[0.0, 0.0], [4.0, 0.0], [1.0, 3.0]])
    # circumcentre by hand: equidistant from the three
    Mx = np.array([2 * (pts[1] - pts[0]), 2 * (pts[2] - pts[0])])
    rhs = np.array([pts[1] @ pts[1] - pts[0] @ pts[0], pts[2] @ pts[2] - pts[0] @ pts[0]])
    centre = np.linalg.solve(Mx, rhs)
    st, _ = _run(*_enclosing(pts), np.array([3.0, 2.5]))
    np.testing.assert_allclose(st.x, centre, atol=1e-6)
    assert st.reason in ("grad_tol", "stalled")
    # the three scenarios share the maximum: the minimax is where a gradient method zig-zags
    J = st.ev.cost
    assert np.ptp(J) < 1e-8


def test_constraint_kept_and_met():
    # the centre (2, 1.25...) is cut off by x <= 1.5: the answer lies on the line, at the
    # minimax of the points over it, which scipy finds in the epigraph form
    pts = np.array([[0.0, 0.0], [4.0, 0.0], [1.0, 3.0]])
    a, b = np.array([1.0, 0.0]), 1.5
    log = []
    st, _ = _run(*_enclosing(pts, (a, b), log=log), np.array([0.5, 0.5]))
    cons = [{"type": "ineq", "fun": lambda v, i=i: v[2] - np.sum((v[:2] - pts[i]) ** 2) - 1}
            for i in range(3)]  # fmt: skip
    cons.append({"type": "ineq", "fun": lambda v: b - a @ v[:2]})
    res = scipy_optimize.minimize(lambda v: v[2], np.array([0.5, 0.5, 20.0]), constraints=cons,
                                  method="SLSQP", options={"ftol": 1e-14})  # fmt: skip
    # held at the target margin (0.002) from the bound, so within that of scipy's point
    assert np.max(st.ev.cost) == pytest.approx(res.fun, rel=1e-2)
    assert st.c[0] > 0.0
    assert all(b - a @ x > 0 for x in log)  # no point beyond the bound was evaluated


def test_diverged_scenario_is_left_first():
    pts = np.array([[0.0, 0.0], [4.0, 0.0], [1.0, 3.0]])
    _, evaluate = _enclosing(pts)

    def evaluate_fn(x):  # the third scenario diverges beyond x0 > 2.5
        ev = evaluate(x)
        div = np.array([False, False, x[0] > 2.5])
        J = np.where(div, 10.0, ev.cost)
        return ev._replace(cost=J, grad=np.where(div[:, None], 0.0, ev.grad), diverged=div)

    con, _ = _enclosing(pts)
    st, _ = _run(con, evaluate_fn, np.array([3.0, 0.0]))
    assert st.diverged == 0 and st.reason is not None


def test_checkpoint_round_trip():
    pts = np.array([[0.0, 0.0], [4.0, 0.0], [1.0, 3.0]])
    con, ev = _enclosing(pts)
    tuner = epigraph.Tuner(SETTINGS, constraint_fn=con, evaluate_fn=ev,
                           points=lambda: np.array([[3.0, 2.5]]), unravel=lambda x: x,
                           batch=3)  # fmt: skip
    state = tuner.init()
    state, _ = tuner.step(state)
    arrays, meta = tuner.save(state)
    back = tuner.load(arrays, meta)
    a, _ = tuner.step(state)
    b, _ = tuner.step(back)
    np.testing.assert_array_equal(a.starts[0].x, b.starts[0].x)
    np.testing.assert_array_equal(a.starts[0].B, b.starts[0].B)


@pytest.mark.slow  # a whole tune (16 s)
@pytest.mark.expensive
def test_tune_max_is_the_epigraph(tmp_path):
    """``dobjax tune`` with the method ``"epigraph"`` lowers the worst training cost; the
    aggregate ``"max"`` under L-BFGS, the epigraph on another aggregate and the epigraph with
    goals are refused in one line, naming the method to use."""
    from tests.helpers import TINY
    from tuning import config
    from tuning import tune as tunelib
    from tuning.errors import UserError

    cfg = config.load(None, {**TINY, "simulation": {"horizon": 0.05},
                             "training": {"batch": 3, "heldout_batch": 2},
                             "lbfgs": {"iterations": 3},
                             "objective": {"aggregate": "max"},
                             "optimizer": {"method": "epigraph"}})  # fmt: skip
    doc = tunelib.tune(cfg, out=tmp_path / "g.json")
    h = doc["history"]
    assert h["method"] == "epigraph"
    assert h["final_cost"] < h["initial_cost"]
    rows = h["per_step"]
    assert all("active_scenarios" in r for r in rows)
    goal = {"metric": "rms_error", "stat": "mean", "bound": 1.0}
    refused = [
        ({"goals": [goal]}, "goals need optimizer.method"),
        ({"optimizer": {"method": "lbfgs"}}, 'minimised by optimizer.method "epigraph"'),
        ({"objective": {"aggregate": "mean"}}, 'needs objective.aggregate "max"'),
    ]
    for over, match in refused:
        with pytest.raises(UserError, match=match) as e:
            config.load(None, {**cfg.to_dict(), **over})
        assert "\n" not in str(e.value)
    assert not (tmp_path / "h.json").exists()


def test_qp_reports_unreachable_targets():
    # c + a.d >= r and c + (-a).d >= r cannot both hold with c = 0 < r
    grads = np.array([[1.0, 0.0]])
    A = np.array([[1.0, 0.0], [-1.0, 0.0]])
    qp = epigraph.solve_qp(np.zeros(1), grads, np.zeros(2), A, np.eye(2), r=np.full(2, 0.1))
    assert qp is None


def test_two_starts_stopped_and_resumed_repeat_the_uninterrupted_run(tmp_path):
    """Through tuning.driver: two starts, stopped after two iterations and resumed from the
    checkpoint, end on the uninterrupted run's point, history and summary."""
    from tuning import driver

    pts = np.array([[0.0, 0.0], [4.0, 0.0], [1.0, 3.0]])
    con, ev = _enclosing(pts)

    def tuner():
        return epigraph.Tuner(SETTINGS._replace(iterations=12), constraint_fn=con,
                              evaluate_fn=ev, points=lambda: np.array([[3.0, 2.5], [0.5, 2.0]]),
                              unravel=lambda x: x, batch=3)  # fmt: skip

    def run(path, **kw):
        return driver.run(tuner(), checkpoint=path, fingerprint="f", checkpoint_every=1, **kw)

    whole = run(tmp_path / "a.npz")
    assert run(tmp_path / "b.npz", stop_after=2) is None
    resumed = run(tmp_path / "b.npz", resume=True)
    np.testing.assert_array_equal(whole.z, resumed.z)
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in whole.history]
    assert strip == [{k: v for k, v in r.items() if k != "wall_s"} for r in resumed.history]
    assert {k: v for k, v in whole.summary.items() if k != "compile_s"} == {
        k: v for k, v in resumed.summary.items() if k != "compile_s"
    }
    assert len(whole.summary["final_costs"]) == 2
