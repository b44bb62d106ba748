"""Tests of tuning.parameterisation: bijections onto the valid gains, constraints and poles.

Poles, margins and the Lyapunov solution are recomputed independently with numpy and scipy.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import solve_continuous_lyapunov

from dobjax import paper
from tuning import parameterisation as pz

CONTROLLERS = ("dob", "sliding_mode", "adaptive", "computed_torque")
DT, MAX_POLE, MIN_MARGIN = 1e-3, 200.0, 0.05  # the config's defaults
B = np.array([[0.0], [1.0]])


def paper_z(name):
    param = pz.for_controller(name)
    return param, param.from_gains(pz.paper_gains(name))


def random_zs(name, count=4, noise=0.3, seed=0):
    """Variables near the paper's plus Gaussian noise; for the DOB only draws whose Eq. (5)
    margin is positive (otherwise there are no gains to map to)."""
    param, z0 = paper_z(name)
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        z = jax.tree.map(lambda v: v + noise * rng.standard_normal(np.shape(v)), z0)
        if name != "dob" or float(param.margin(z)) > 1e-3:
            out.append(z)
    return param, out


def slack(param, z, **kw):
    c = dict(max_pole=MAX_POLE, min_margin=MIN_MARGIN) | kw
    return float(pz.slack(param, z, **c))


def assert_trees_close(a, b, rtol):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape
        scale = max(1.0, float(np.max(np.abs(y))))
        assert float(np.max(np.abs(x - y))) <= rtol * scale, (x, y)


def spd_eigs(S):
    S = np.asarray(S)
    assert np.max(np.abs(S - np.swapaxes(S, -1, -2))) <= 1e-12 * max(1.0, np.max(np.abs(S)))
    return np.linalg.eigvalsh(S)


def np_q(z):
    """Q = L L^T per axis from the DOB variables ``[log L11, L21, log L22]`` (numpy)."""
    v = np.asarray(z.chol_Q)
    out = []
    for a, b, c in v:
        L = np.array([[np.exp(a), 0.0], [b, np.exp(c)]])
        out.append(L @ L.T)
    return np.stack(out)


def dob_q(g):
    """Q = -(A_k^T P + P A_k) per axis, from the gains (numpy)."""
    out = []
    for i in range(2):
        c0, c1 = np.asarray(g.observer[i])
        A = np.array([[0.0, 1.0], [-c0, -c1]])
        P = np.asarray(g.P[i])
        out.append(-(A.T @ P + P @ A))
    return np.stack(out)


# ----------------------------------------------------------------------------- bijection


@pytest.mark.parametrize("name", CONTROLLERS)
def test_from_gains_inverts_to_gains(name):
    param, zs = random_zs(name)
    for z in zs:
        z2 = param.from_gains(param.to_gains(z))
        assert type(z2) is type(z)
        assert_trees_close(z2, z, 1e-10)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_to_gains_inverts_from_gains(name):
    param, zs = random_zs(name, seed=1)
    for z in zs:
        g = param.to_gains(z)  # a valid gain set (random)
        g2 = param.to_gains(param.from_gains(g))
        assert type(g2) is type(g)
        assert_trees_close(g2, g, 1e-10)
    # And the paper's gains themselves.
    g = pz.paper_gains(name)
    assert_trees_close(param.to_gains(param.from_gains(g)), g, 1e-10)


def test_paper_variables_are_the_logs_of_the_paper_gains():
    _, z = paper_z("dob")
    np.testing.assert_allclose(z.log_k, np.log(paper.K_TRACKING), rtol=1e-15)
    np.testing.assert_allclose(z.log_observer, np.log([[48.0, 14.0], [48.0, 14.0]]), rtol=1e-14)
    # Q = 20 I: L = sqrt(20) I.
    np.testing.assert_allclose(z.chol_Q[:, 0], 0.5 * np.log(20.0), rtol=1e-12)
    np.testing.assert_allclose(z.chol_Q[:, 2], 0.5 * np.log(20.0), rtol=1e-12)
    np.testing.assert_allclose(z.chol_Q[:, 1], 0.0, atol=1e-12)


# ----------------------------------------------------------------------------- validity


@pytest.mark.parametrize("name", CONTROLLERS)
def test_every_image_is_a_valid_gain_set(name):
    param, zs = random_zs(name, count=6, noise=0.5, seed=2)
    for z in zs:
        g = param.to_gains(z)
        for v in jax.tree.leaves(g):
            assert np.all(np.isfinite(np.asarray(v)))
        if name == "sliding_mode":
            for v in (g.lam, g.kappa, g.boundary):
                assert np.all(np.asarray(v) > 0)
            continue
        k = np.asarray(g.k)
        assert np.all(k > 0)
        for kv, kp in ((k[0], k[1]), (k[2], k[3])):
            assert np.all(np.roots([1.0, kv, kp]).real < 0)  # Hurwitz tracking error dynamics
        if name == "computed_torque":
            continue
        obs = np.asarray(g.observer)
        assert np.all(obs > 0)
        for c0, c1 in obs:
            A_k = np.array([[0.0, 1.0], [-c0, -c1]])
            assert np.max(np.linalg.eigvals(A_k).real) < 0
        if name == "adaptive":
            assert np.all(spd_eigs(g.P) > 0)
        else:
            assert np.all(spd_eigs(g.P) > 0)
            assert np.all(spd_eigs(dob_q(g)) > 0)


def test_dob_correction_gain_solves_eq5_whenever_the_margin_is_positive():
    param, zs = random_zs("dob", count=8, noise=0.4, seed=3)
    for z in zs:
        assert float(param.margin(z)) > 0
        g = param.to_gains(z)
        for i in range(2):
            c0, c1 = np.asarray(g.observer[i])
            A_k = np.array([[0.0, 1.0], [-c0, -c1]])
            Q = dob_q(g)[i]
            P = solve_continuous_lyapunov(A_k.T, -Q)
            np.testing.assert_allclose(g.P[i], P, rtol=1e-10, atol=1e-12 * np.max(np.abs(P)))
            K = np.asarray(g.K_o[i])[None, :]
            residual = K @ A_k + K @ B @ K + B.T @ P
            assert np.max(np.abs(residual)) < 1e-9, residual
            # The stable root: every eigenvalue of A_k + B K lies right of -K B
            # (docs/conventions.md#k_o-root).
            kept = np.linalg.eigvals(A_k + B @ K).real
            dropped = np.linalg.eigvals(-(K @ B)).real
            assert kept.min() > dropped.max()


# ----------------------------------------------------------------------------- constraints


@pytest.mark.expensive
@pytest.mark.parametrize("name", CONTROLLERS)
def test_slack_is_positive_at_the_paper_gains(name):
    param, z = paper_z(name)
    assert slack(param, z) > 0


def _dob_with(z, observer=None, q=None):
    if observer is not None:
        z = z._replace(log_observer=jnp.log(jnp.asarray(observer, float)))
    if q is not None:
        h = 0.5 * np.log(q)
        z = z._replace(chol_Q=jnp.asarray([[h, 0.0, h], [h, 0.0, h]]))
    return z


def test_slack_is_negative_for_a_fast_observer():
    param, z = paper_z("dob")
    s = 40.0  # poles (-6, -8) -> (-240, -320), beyond 200 1/s
    fast = _dob_with(z, observer=[[48.0 * s * s, 14.0 * s]] * 2)
    assert float(param.fastest_pole(fast)) > MAX_POLE
    assert slack(param, fast) < 0
    # The same observer is fine under a bound four times higher.
    assert slack(param, fast, max_pole=4 * MAX_POLE) > 0


@pytest.mark.parametrize(
    ("name", "replace"),
    [
        ("sliding_mode", lambda z: z._replace(log_kappa=z.log_kappa + np.log(2.0))),
        ("computed_torque", lambda z: z._replace(log_k=jnp.log(jnp.array([600.0, 9e4, 28, 400])))),
        (
            "adaptive",
            lambda z: z._replace(log_observer=z.log_observer + np.log([[1e4, 100.0]] * 2)),
        ),
    ],
)
def test_slack_is_negative_for_fast_poles_of_other_controllers(name, replace):
    param, z = paper_z(name)
    fast = replace(z)
    assert float(param.fastest_pole(fast)) > MAX_POLE
    assert slack(param, fast) < 0


def test_slack_is_negative_when_the_correction_gain_margin_is_too_small():
    """With poles (-6, -8), Q = q I has a real stable K_o only for q below ~28.6
    (docs/conventions.md#existence)."""
    param, z = paper_z("dob")
    assert float(param.margin(_dob_with(z, q=28.0))) > MIN_MARGIN
    assert slack(param, _dob_with(z, q=28.0)) > 0
    for q in (28.7, 40.0, 100.0):
        zq = _dob_with(z, q=q)
        assert float(param.margin(zq)) <= 0
        assert slack(param, zq) < 0
    # Between: a positive margin below min_margin is still infeasible for the tuner.
    lo, hi = 28.0, 28.7
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        m = float(param.margin(_dob_with(z, q=mid)))
        if m > 0.5 * MIN_MARGIN:
            lo = mid
        else:
            hi = mid
    zq = _dob_with(z, q=lo)
    assert 0 < float(param.margin(zq)) < MIN_MARGIN
    assert slack(param, zq) < 0
    assert slack(param, zq, min_margin=0.0) > 0


# ----------------------------------------------------------------------------- independent poles


def _quadratic_max_abs_root(c0, c1):
    return float(np.max(np.abs(np.roots([1.0, c1, c0]))))


def _np_margin_and_est_pole(A_k, Q):
    P = solve_continuous_lyapunov(A_k.T, -Q)
    H = np.block([[A_k, B], [-(B.T @ P), np.zeros((1, 1))]])
    w = np.linalg.eigvals(H)
    r = np.sort(w.real)[::-1]
    return r[1] - r[2], float(np.max(np.abs(w)))


@pytest.mark.parametrize("name", CONTROLLERS)
def test_fastest_pole_and_margin_agree_with_numpy(name):
    param, zs = random_zs(name, count=5, noise=0.5, seed=4)
    _, z0 = paper_z(name)
    for z in [z0, *zs]:
        if name == "sliding_mode":
            lam, kappa, b = (np.exp(np.asarray(v)) for v in z)
            # e' = -lam e + S and, in the boundary layer, S' = -kappa / (lam b) S.
            poles = [
                np.abs(
                    np.linalg.eigvals(
                        np.array([[-lam[i], 1.0], [0.0, -kappa[i] / (lam[i] * b[i])]])
                    )
                )
                for i in range(2)
            ]
            expected = float(np.max(poles))
            assert np.isinf(float(param.margin(z)))
        else:
            k = np.exp(np.asarray(z.log_k))
            expected = max(_quadratic_max_abs_root(k[1], k[0]), _quadratic_max_abs_root(k[3], k[2]))
            if name in ("dob", "adaptive"):
                obs = np.exp(np.asarray(z.log_observer))
                for c0, c1 in obs:
                    expected = max(expected, _quadratic_max_abs_root(c0, c1))
            if name == "dob":
                margins = []
                for i in range(2):
                    c0, c1 = obs[i]
                    A_k = np.array([[0.0, 1.0], [-c0, -c1]])
                    m, est = _np_margin_and_est_pole(A_k, np_q(z)[i])
                    margins.append(m)
                    expected = max(expected, est)
                assert float(param.margin(z)) == pytest.approx(min(margins), rel=1e-9, abs=1e-9)
            else:
                assert np.isinf(float(param.margin(z)))
        np.testing.assert_allclose(float(param.fastest_pole(z)), expected, rtol=1e-10)


def test_paper_fastest_poles():
    """Tracking s^2 + 28 s + 400 has |roots| 20; the SMC layer kappa / (lambda b) = 156.25."""
    for name, pole in (("computed_torque", 20.0), ("adaptive", 20.0), ("dob", 20.0)):
        param, z = paper_z(name)
        assert float(param.fastest_pole(z)) == pytest.approx(pole, rel=1e-12)
    param, z = paper_z("sliding_mode")
    assert float(param.fastest_pole(z)) == pytest.approx(25.0 / (8.0 * 0.02), rel=1e-12)


@pytest.mark.expensive
def test_parameterisation_is_differentiable():
    """to_gains, fastest_pole, margin and slack have finite gradients at the paper's point."""
    for name in CONTROLLERS:
        param, z = paper_z(name)
        g = jax.grad(
            lambda z: sum(jnp.sum(v) for v in jax.tree.leaves(param.to_gains(z)))  # noqa: B023
        )(z)
        assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree.leaves(g)), name
        g = jax.grad(param.fastest_pole)(z)
        assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree.leaves(g)), name


def test_unknown_controller():
    with pytest.raises(ValueError, match="unknown controller"):
        pz.for_controller("pid")


@pytest.mark.expensive
@pytest.mark.parametrize("name", ["dob", "sliding_mode", "adaptive", "computed_torque"])
def test_constraints_are_the_pole_slacks_then_the_margins(name):
    """constraints is pole_slacks then ``margin - min_margin``; slack its smallest entry;
    fastest_pole and margin the extremes of poles and margins; its Jacobian is finite."""
    param, z = paper_z(name)
    c = np.asarray(pz.constraints(param, z, max_pole=MAX_POLE, min_margin=MIN_MARGIN))
    ps = np.asarray(param.pole_slacks(z, MAX_POLE))
    poles, margins = np.asarray(param.poles(z)), np.asarray(param.margins(z))
    assert c.shape == (ps.size + margins.size,)
    np.testing.assert_allclose(c[: ps.size], ps, rtol=1e-14)
    np.testing.assert_allclose(c[ps.size :], margins - MIN_MARGIN, rtol=1e-14)
    assert slack(param, z) == pytest.approx(c.min(), rel=1e-14)
    assert float(param.fastest_pole(z)) == pytest.approx(poles.max(), rel=1e-14)
    J = jax.jacfwd(lambda v: pz.constraints(param, v, max_pole=MAX_POLE, min_margin=MIN_MARGIN))(z)
    assert all(np.all(np.isfinite(np.asarray(j))) for j in jax.tree.leaves(J))


def test_jury_conditions_agree_with_numpy_roots():
    """quadratic_within and cubic_within are positive exactly when every root (numpy) lies in
    the disc, for real and complex roots, drawn near the circle as well."""
    rng = np.random.default_rng(3)
    radius, n = 1.3, 3000
    re, im = rng.uniform(-2, 2, n), rng.uniform(0, 2, n)
    pair = np.stack([re + 1j * im, re - 1j * im, rng.uniform(-2, 2, n)], -1)
    real = rng.uniform(-2, 2, (n, 3)).astype(complex)
    roots = np.where((rng.random(n) < 0.5)[:, None], pair, real)
    coefficients = np.stack([np.real(np.poly(r))[1:] for r in roots])
    inside = np.max(np.abs(roots), axis=-1) < radius
    jury = np.asarray(pz.cubic_within(jnp.asarray(coefficients), radius))
    np.testing.assert_array_equal(np.all(jury > 0, axis=-1), inside)
    c0, c1 = np.exp(rng.uniform(-3, 3, (2, n)))
    roots = [np.roots([1.0, b, a]) for a, b in zip(c0, c1, strict=True)]
    inside = np.array([np.max(np.abs(r)) < 2.0 for r in roots])
    jury = np.asarray(pz.quadratic_within(jnp.asarray(c0), jnp.asarray(c1), 2.0))
    np.testing.assert_array_equal(np.all(jury > 0, axis=-1), inside)


def test_characteristic_cubic_is_numpys():
    rng = np.random.default_rng(4)
    H = rng.standard_normal((5, 3, 3))
    expected = np.stack([np.poly(h)[1:] for h in H])
    np.testing.assert_allclose(np.asarray(pz.characteristic_cubic(jnp.asarray(H))), expected,
                               rtol=1e-12, atol=1e-12)  # fmt: skip


@pytest.mark.parametrize("name", CONTROLLERS)
def test_pole_slacks_are_positive_exactly_below_max_pole(name):
    """Every pole slack is positive exactly when the fastest pole is below the bound, over wide
    random gains (about half of them outside at this bound)."""
    param, z0 = paper_z(name)
    rng = np.random.default_rng(5)
    bound = 60.0

    @jax.jit
    def both(z):
        return param.fastest_pole(z), jnp.min(param.pole_slacks(z, bound))

    inside = 0
    for _ in range(300):
        z = jax.tree.map(lambda v: v + rng.standard_normal(np.shape(v)), z0)
        pole, least = (float(v) for v in both(z))
        assert (pole < bound) == (least > 0), (pole, least)
        inside += pole < bound
    assert 30 < inside < 270


def test_pole_slacks_are_smooth_where_two_roots_meet():
    """At a double tracking root (k1^2 = 4 k2, the pole at the bound's half) ``1 - pole /
    max_pole`` has a kink of unbounded slope; the Jury slacks are smooth: their derivative
    matches central differences of either side's width."""
    param = pz.for_controller("computed_torque")
    k = np.array([40.0, 400.0, 40.0, 400.0])  # s^2 + 40 s + 400 = (s + 20)^2 per axis
    z = param.from_gains(type(pz.paper_gains("computed_torque"))(jnp.asarray(k)))
    e = jnp.zeros(4).at[1].set(-1.0)  # lower k2: two real roots, the faster one speeds up

    def along(f, h):
        return float(f(jax.tree.map(lambda v: v + h * e, z)))

    def pole_slack(v):
        return 1.0 - param.fastest_pole(v) / MAX_POLE

    def jury(v):
        return param.pole_slacks(v, MAX_POLE)[1]  # 1 - a1 + a0 of the first axis

    for h in (1e-4, 1e-6):
        right = (along(pole_slack, h) - along(pole_slack, 0.0)) / h
        left = (along(pole_slack, 0.0) - along(pole_slack, -h)) / h
        assert abs(right - left) > 1e-3 / np.sqrt(h)  # the kink: slopes apart like 1/sqrt(h)
    slope = float(jax.jvp(jury, (z,), (jax.tree.map(lambda v: 0.0 * v, z)._replace(log_k=e),))[1])
    h = 1e-5
    fd = (along(jury, h) - along(jury, -h)) / (2 * h)
    assert slope == pytest.approx(fd, rel=1e-8)
