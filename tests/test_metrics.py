"""Tests of dobjax.metrics on synthetic trajectories built from analytic signals.

The error is ``e(t) = A sin(w t + p)`` per axis on top of a reference, the control a sum of
sines plus a bias; samples carry the exact derivatives, as a rollout's do. RMS and mean values
are compared with closed forms, maxima with the amplitude, total variation with a root-finding
reference; the cubic Hermite interpolant behind the metrics makes all of them converge at
O(dt^4).
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

from dobjax.metrics import compute_metrics
from dobjax.scenario import ReferenceSample
from dobjax.simulation import Trajectory

T = 3.0
A = np.array([0.3, 0.05])
W = 2 * np.pi * np.array([0.77, 1.31])
PH = np.array([0.4, -1.1])
BIAS = np.array([2.0, -1.0])
C = np.array([[10.0, 3.0, 1.5], [-4.0, 7.0, 2.0]])
OM = 2 * np.pi * np.array([[0.5, 2.3, 4.1], [0.9, 1.7, 3.3]])
PS = np.array([[0.1, 1.0, 2.0], [0.5, -0.3, 1.2]])


def e_fn(t):
    return A * np.sin(W * t + PH), A * W * np.cos(W * t + PH)


def u_fn(t):
    t = np.asarray(t)[..., None, None]
    u = BIAS + np.sum(C * np.sin(OM * t + PS), axis=-1)
    du = np.sum(C * OM * np.cos(OM * t + PS), axis=-1)
    return u, du


def bump_fn(t):
    """5 (1 - t)^3 before t = 1, zero after: C^2 at t = 1, so the grid resolves it."""
    s = np.maximum(1.0 - t, 0.0)
    return 5.0 * s**3, -15.0 * s**2


def make_traj(n, bump=False):
    t = np.linspace(0.0, T, n + 1)
    tc = t[:, None]
    qd = np.concatenate([np.pi + 0.3 * np.sin(2 * tc), 1 + 0.1 * np.cos(3 * tc)], axis=-1)
    dqd = np.concatenate([0.6 * np.cos(2 * tc), -0.3 * np.sin(3 * tc)], axis=-1)
    e, de = e_fn(tc)
    if bump:
        b, db = bump_fn(tc)
        e, de = e + b, de + db
    q, dq = qd + e, dqd + de
    x = np.stack([q[:, 0], dq[:, 0], q[:, 1], dq[:, 1]], axis=-1)
    u, du = u_fn(t)
    a = jnp.asarray
    ref = ReferenceSample(a(qd), a(dqd), a(np.zeros_like(qd)))
    return Trajectory(a(t), a(x), ref, a(u), a(du), (), a(False), a(np.inf))


def mean_sq_sine(a, b):
    """Time average of (A sin(W t + PH))^2 over [a, b]."""
    return A**2 / 2 - A**2 / (4 * W * (b - a)) * (
        np.sin(2 * (W * b + PH)) - np.sin(2 * (W * a + PH))
    )


def mean_sine(a, b):
    return -A / (W * (b - a)) * (np.cos(W * b + PH) - np.cos(W * a + PH))


def mean_sq_control():
    """Time average of u^2 over [0, T], in closed form (products of sines)."""

    def int_cos(alpha, beta):  # integral of cos(alpha t + beta) over [0, T]
        if alpha == 0.0:
            return T * np.cos(beta)
        return (np.sin(alpha * T + beta) - np.sin(beta)) / alpha

    out = []
    for j in range(2):
        total = BIAS[j] ** 2 * T
        for k in range(3):
            # 2 b c sin(w t + p) = 2 b c cos(w t + p - pi/2)
            total += 2 * BIAS[j] * C[j, k] * int_cos(OM[j, k], PS[j, k] - np.pi / 2)
            for m in range(3):
                # sin a sin b = (cos(a - b) - cos(a + b)) / 2
                total += (
                    C[j, k]
                    * C[j, m]
                    * 0.5
                    * (
                        int_cos(OM[j, k] - OM[j, m], PS[j, k] - PS[j, m])
                        - int_cos(OM[j, k] + OM[j, m], PS[j, k] + PS[j, m])
                    )
                )
        out.append(total / T)
    return np.array(out)


def total_variation_control():
    """Sum of |u| increments between the roots of u' (bracketed on a fine grid, then brentq)."""
    out = []
    for j in range(2):

        def u(s, j=j):
            return u_fn(s)[0][j]

        def du(s, j=j):
            return u_fn(s)[1][j]

        grid = np.linspace(0.0, T, 30001)
        g = u_fn(grid)[1][:, j]
        roots = [
            brentq(du, grid[i], grid[i + 1], xtol=1e-15) for i in np.nonzero(g[:-1] * g[1:] < 0)[0]
        ]
        pts = [0.0, *roots, T]
        out.append(sum(abs(u(b) - u(a)) for a, b in itertools.pairwise(pts)))
    return np.array(out) / T


EXACT = {
    "rms_error": np.sqrt(mean_sq_sine(0.0, T)),
    "rms_error_after_1s": np.sqrt(mean_sq_sine(1.0, T)),
    "mean_error_after_1s": mean_sine(1.0, T),
    "max_abs_error": A,
    "rms_control": np.sqrt(mean_sq_control()),
    "control_variation_per_s": total_variation_control(),
}

metrics_jit = jax.jit(compute_metrics, static_argnames="settle_time")
NS = (150, 300, 600)  # dt = 0.02, 0.01, 0.005


@pytest.fixture(scope="module")
def errors():
    out = {k: [] for k in EXACT}
    for n in NS:
        m = metrics_jit(make_traj(n))
        for k, v in EXACT.items():
            out[k].append(np.abs(np.asarray(getattr(m, k)) - v) / np.abs(v))
    return {k: np.array(v) for k, v in out.items()}


def test_closed_forms_are_consistent():
    """The references themselves, against a brute-force fine-grid average."""
    t = np.linspace(0.0, T, 600001)
    u = u_fn(t)[0]
    np.testing.assert_allclose(np.trapezoid(u**2, t, axis=0) / T, mean_sq_control(), rtol=1e-9)
    e = e_fn(t[:, None])[0]
    np.testing.assert_allclose(np.trapezoid(e**2, t, axis=0) / T, mean_sq_sine(0, T), rtol=1e-9)
    tv = np.sum(np.abs(np.diff(u, axis=0)), axis=0) / T
    np.testing.assert_allclose(tv, total_variation_control(), rtol=1e-8)


@pytest.mark.expensive
@pytest.mark.parametrize("name", list(EXACT))
def test_metric_is_accurate_on_a_coarse_grid(name, errors):
    err = errors[name]
    assert np.all(err[0] < 1e-4), err  # dt = 0.02
    assert np.all(err[1] < 1e-5), err  # dt = 0.01 (at most 10 samples per period of u)
    assert np.all(err[2] < 1e-6), err  # dt = 0.005


@pytest.mark.parametrize(
    "name", ["rms_error", "rms_error_after_1s", "mean_error_after_1s", "rms_control"]
)
def test_integral_metrics_converge_at_fourth_order(name, errors):
    err = errors[name]
    ratios = err[:-1] / err[1:]
    assert np.all((ratios > 14.0) & (ratios < 18.5)), ratios


def test_total_variation_converges_at_fourth_order(errors):
    """TV sums the cubic at its turning points, whose errors depend on where they fall."""
    err = errors["control_variation_per_s"]
    ratios = err[:-1] / err[1:]
    assert np.all((ratios > 8.0) & (ratios < 32.0)), ratios


def test_max_abs_error_within_hermite_bound(errors):
    """|max|p| - max|e|| <= max|p - e| <= h^4 / 384 max|e''''| = A (w h)^4 / 384."""
    err = errors["max_abs_error"]
    for i, n in enumerate(NS):
        h = T / n
        assert np.all(err[i] <= (W * h) ** 4 / 384.0), (n, err[i], (W * h) ** 4 / 384)


def test_after_1s_ignores_the_first_second():
    """A large transient before t = 1 changes rms_error but not rms_error_after_1s."""
    clean = metrics_jit(make_traj(600))
    bumped = metrics_jit(make_traj(600, bump=True))
    np.testing.assert_allclose(bumped.rms_error_after_1s, EXACT["rms_error_after_1s"], rtol=1e-8)
    np.testing.assert_allclose(bumped.mean_error_after_1s, EXACT["mean_error_after_1s"], rtol=1e-6)
    np.testing.assert_array_equal(bumped.rms_error_after_1s, clean.rms_error_after_1s)
    assert np.all(np.asarray(bumped.rms_error) > 2 * np.asarray(clean.rms_error))
    np.testing.assert_allclose(bumped.max_abs_error, 5.0 + A * np.sin(PH), rtol=1e-12)  # at t = 0
    # rms_error over [0, T]: the bump's contribution in closed form.
    # mean of (s + b)^2 = mean s^2 + 2 mean(s b) + mean b^2; checked against a fine quadrature.
    t = np.linspace(0.0, 1.0, 400001)
    s, b = e_fn(t[:, None])[0], bump_fn(t[:, None])[0]
    extra = np.trapezoid(2 * s * b + b**2, t, axis=0)
    want = np.sqrt(mean_sq_sine(0.0, T) + extra / T)
    np.testing.assert_allclose(bumped.rms_error, want, rtol=1e-8)
    # settle_time is honoured: the window [2, T].
    later = metrics_jit(make_traj(600, bump=True), settle_time=2.0)
    np.testing.assert_allclose(later.rms_error_after_1s, np.sqrt(mean_sq_sine(2.0, T)), rtol=1e-8)


def test_exact_for_cubic_signals():
    """A cubic error and a cubic control are interpolated exactly: metrics to round-off."""
    n = 7
    t = np.linspace(0.0, 2.0, n + 1)
    coef = np.array([[0.1, -0.5], [1.0, 0.3], [-1.2, 0.4], [0.35, -0.2]])  # e = sum c_k t^k

    def poly(tt, c):
        tt = tt[:, None]
        return c[0] + c[1] * tt + c[2] * tt**2 + c[3] * tt**3, c[1] + 2 * c[2] * tt + 3 * c[
            3
        ] * tt**2

    e, de = poly(t, coef)
    uc = np.array([[1.0, -2.0], [-3.0, 1.0], [0.5, 2.5], [0.4, -1.0]])
    u, du = poly(t, uc)
    x = np.stack([e[:, 0], de[:, 0], e[:, 1], de[:, 1]], axis=-1)
    z = np.zeros_like(e)
    a = jnp.asarray
    traj = Trajectory(
        a(t), a(x), ReferenceSample(a(z), a(z), a(z)), a(u), a(du), (), a(False), a(np.inf)
    )
    m = metrics_jit(traj)

    fine = np.linspace(0.0, 2.0, 2_000_001)
    ef, uf = poly(fine, coef)[0], poly(fine, uc)[0]
    # Exact polynomial integrals.
    for j in range(2):
        p = np.polynomial.Polynomial(coef[:, j])
        want = np.sqrt((p**2).integ()(2.0) / 2.0)
        np.testing.assert_allclose(m.rms_error[j], want, rtol=1e-13)
        pu = np.polynomial.Polynomial(uc[:, j])
        np.testing.assert_allclose(
            m.rms_control[j], np.sqrt((pu**2).integ()(2.0) / 2.0), rtol=1e-13
        )
        crit = [r.real for r in p.deriv().roots() if abs(r.imag) < 1e-14 and 0 <= r.real <= 2]
        want_max = max(abs(p(s)) for s in [0.0, 2.0, *crit])
        np.testing.assert_allclose(m.max_abs_error[j], want_max, rtol=1e-13)
        critu = sorted(r.real for r in pu.deriv().roots() if abs(r.imag) < 1e-14 and 0 < r.real < 2)
        pts = [0.0, *critu, 2.0]
        tv = sum(abs(pu(b) - pu(a)) for a, b in itertools.pairwise(pts))
        np.testing.assert_allclose(m.control_variation_per_s[j], tv / 2.0, rtol=1e-13)
    # And the brute-force view of the same numbers.
    np.testing.assert_allclose(m.max_abs_error, np.max(np.abs(ef), axis=0), rtol=1e-9)
    np.testing.assert_allclose(
        m.control_variation_per_s, np.sum(np.abs(np.diff(uf, axis=0)), axis=0) / 2.0, rtol=1e-9
    )


def test_vmap_and_diverged_flag():
    trajs = [make_traj(300), make_traj(300, bump=True)._replace(diverged=jnp.asarray(True))]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *trajs)
    ms = jax.jit(jax.vmap(compute_metrics))(stacked)
    np.testing.assert_array_equal(ms.diverged, [False, True])
    for i, tr in enumerate(trajs):
        single = metrics_jit(tr)
        for a, b in zip(ms, single, strict=True):
            if b is None:  # the actuator's metrics, not asked for
                assert a is None
                continue
            np.testing.assert_allclose(a[i], b, rtol=1e-14)
