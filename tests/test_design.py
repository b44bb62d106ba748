"""Tests of dobjax.design: Lyapunov solve, correction gain of Eq. (5), derivatives, validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from dobjax.design import (
    DesignError,
    coefficients_from_poles,
    correction_gain,
    correction_gain_margin,
    lyapunov,
    lyapunov_feasible,
    observer_error_matrix,
)

A_PAPER = np.array([[0.0, 1.0], [-48.0, -14.0]])
B_AXIS = np.array([[0.0], [1.0]])
Q_PAPER = 20.0 * np.eye(2)


# ----------------------------------------------------------------------------- helpers


def random_hurwitz(rng, n):
    M = rng.standard_normal((n, n))
    shift = np.max(np.linalg.eigvals(M).real) + 0.5 + rng.uniform()
    return M - shift * np.eye(n)


def random_spd(rng, n, floor=0.1):
    L = rng.standard_normal((n, n))
    return L @ L.T + floor * np.eye(n)


def residual_eq5(K, A_k, B, P):
    K = np.asarray(K)
    return K @ A_k + K @ B @ K + B.T @ P


def jacobian_eq5(K, A_k, B):
    """Row-major Kronecker form of d -> d (A_k + B K) + (K B) d, built independently here."""
    n, m = B.shape
    return np.kron(np.eye(m), (A_k + B @ K).T) + np.kron(K @ B, np.eye(n))


def is_stable_equilibrium(K, A_k, B):
    """K is an asymptotically stable equilibrium of (A6) iff eig(Jacobian of F) all have Re > 0."""
    return bool(np.all(np.linalg.eigvals(jacobian_eq5(np.asarray(K), A_k, B)).real > 0.0))


def central_difference(f, x, dx, eps=1e-6):
    return (np.asarray(f(x + eps * dx)) - np.asarray(f(x - eps * dx))) / (2.0 * eps)


def rel_err(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-12)


def paper_roots():
    """All real roots K = [a, b] of Eq. (5) for the paper's case, by polynomial elimination.

    With A_k = [[0, 1], [-c0, -c1]], B = [0; 1]: -c0 b + a b + P21 = 0 and
    a - c1 b + b^2 + P22 = 0, so a = c1 b - b^2 - P22 and -b^3 + c1 b^2 - (P22 + c0) b + P21 = 0.
    """
    P = scipy.linalg.solve_continuous_lyapunov(A_PAPER.T, -Q_PAPER)
    c0, c1 = 48.0, 14.0
    bs = np.roots([-1.0, c1, -(P[1, 1] + c0), P[1, 0]])
    bs = np.sort(bs[np.abs(bs.imag) < 1e-9].real)
    return [np.array([[c1 * b - b * b - P[1, 1], b]]) for b in bs], P


# ----------------------------------------------------------------------------- Lyapunov


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6])
def test_lyapunov_matches_scipy(n):
    rng = np.random.RandomState(n)
    for _ in range(3):
        A = random_hurwitz(rng, n)
        Q = random_spd(rng, n)
        P = np.asarray(lyapunov(A, Q))
        P_ref = scipy.linalg.solve_continuous_lyapunov(A.T, -Q)
        assert rel_err(P, P_ref) < 1e-9
        assert np.allclose(P, P.T)
        assert np.max(np.abs(A.T @ P + P @ A + Q)) < 1e-9 * np.max(np.abs(Q))


def test_paper_values():
    A_k = np.asarray(observer_error_matrix(coefficients_from_poles(-6.0, -8.0)))
    np.testing.assert_array_equal(A_k, A_PAPER)
    P = np.asarray(lyapunov(A_k, Q_PAPER))
    np.testing.assert_allclose(P, [[37.92, 0.21], [0.21, 0.73]], atol=0.01)
    np.testing.assert_allclose(P, [[37.9167, 0.2083], [0.2083, 0.7292]], atol=1e-4)
    K = np.asarray(correction_gain(A_k, B_AXIS, P))
    assert K.shape == (1, 2)
    np.testing.assert_allclose(K, [[47.97, 7.55]], atol=0.01)
    np.testing.assert_allclose(K, [[47.972, 7.546]], atol=1e-3)
    assert np.max(np.abs(residual_eq5(K, A_k, B_AXIS, P))) < 1e-9
    assert is_stable_equilibrium(K, A_k, B_AXIS)


def test_paper_other_roots_are_unstable():
    roots, P = paper_roots()
    assert len(roots) == 3
    K = np.asarray(correction_gain(A_PAPER, B_AXIS, P))
    for R in roots:
        assert np.max(np.abs(residual_eq5(R, A_PAPER, B_AXIS, P))) < 1e-9
    stable = [R for R in roots if is_stable_equilibrium(R, A_PAPER, B_AXIS)]
    assert len(stable) == 1
    np.testing.assert_allclose(stable[0], K, atol=1e-9)
    others = sorted((R for R in roots if not np.allclose(R, K, atol=1e-6)), key=lambda R: R[0, 0])
    np.testing.assert_allclose(others[0], [[-0.669, 0.00428]], atol=1e-3, rtol=1e-2)
    np.testing.assert_allclose(others[1], [[47.968, 6.449]], atol=1e-3)


def test_kronecker_jacobian_convention():
    """The test's Kronecker Jacobian agrees with autodiff of F(K) = K A_k + K B K + B^T P."""
    rng = np.random.RandomState(0)
    n, m = 3, 2
    A_k, B, P, K = (rng.standard_normal(s) for s in [(n, n), (n, m), (n, n), (m, n)])
    J = jax.jacfwd(lambda K: K @ A_k + K @ B @ K + B.T @ P)(K).reshape(m * n, m * n)
    np.testing.assert_allclose(J, jacobian_eq5(K, A_k, B), atol=1e-12)


def _integrate_a6(K0, P, t_end=40.0):
    def rhs(_, k):
        return -residual_eq5(k.reshape(1, 2), A_PAPER, B_AXIS, P).reshape(-1)

    def escape(_, k):
        return 1e6 - np.max(np.abs(k))

    escape.terminal = True
    return solve_ivp(
        rhs,
        (0.0, t_end),
        np.asarray(K0, float),
        method="LSODA",
        rtol=1e-10,
        atol=1e-12,
        events=escape,
    )


@pytest.mark.parametrize("K0", [[0.0, 1.0], [0.0, 10.0], [10.0, 3.0], [-10.0, 8.0], [48.0, 7.0]])
def test_flow_a6_converges_to_correction_gain(K0):
    P = np.asarray(lyapunov(A_PAPER, Q_PAPER))
    K_o = np.asarray(correction_gain(A_PAPER, B_AXIS, P))
    sol = _integrate_a6(K0, P)
    assert sol.status == 0
    np.testing.assert_allclose(sol.y[:, -1], K_o.reshape(-1), rtol=1e-6, atol=1e-6)


def test_flow_a6_from_zero_escapes():
    """K = 0 lies in the basin of no equilibrium: next to the source (-0.669, 0.00428), b' < 0
    and b' ~ -b^2 drives b to -inf in finite time. So (A6) must not be started at K = 0."""
    P = np.asarray(lyapunov(A_PAPER, Q_PAPER))
    sol = _integrate_a6([0.0, 0.0], P)
    assert sol.status == 1 and sol.t[-1] < 40.0
    assert sol.y[1, -1] < -1e5


@pytest.mark.expensive
@pytest.mark.parametrize("m", [1, 2])
@pytest.mark.parametrize("n", [2, 3, 4])
def test_correction_gain_random(m, n):
    rng = np.random.RandomState(100 * m + n)
    feasible = 0
    for _ in range(8):
        A_k = random_hurwitz(rng, n)
        B = rng.standard_normal((n, m))
        P = random_spd(rng, n) * rng.uniform(0.05, 1.0)
        margin = float(correction_gain_margin(A_k, B, P))
        if margin <= 0.0:  # split conjugate pair: exactly zero margin
            with pytest.raises(DesignError, match="no real stable solution"):
                correction_gain(A_k, B, P)
            continue
        if margin < 1e-3:  # feasible but ill-conditioned: skip the draw
            continue
        feasible += 1
        K = np.asarray(correction_gain(A_k, B, P))
        assert K.shape == (m, n)
        res = np.max(np.abs(residual_eq5(K, A_k, B, P)))
        size = max(1.0, np.max(np.abs(B.T @ P)), np.max(np.abs(K)) ** 2)
        assert res < 1e-9 * size
        assert is_stable_equilibrium(K, A_k, B)
    assert feasible >= 3, f"only {feasible} of 8 draws feasible"


# ----------------------------------------------------------------------------- derivatives


def test_lyapunov_derivatives_match_finite_differences():
    rng = np.random.RandomState(7)
    n = 3
    A = random_hurwitz(rng, n)
    Q = random_spd(rng, n)
    W = rng.standard_normal((n, n))

    def scalar(A, Q):
        return jnp.sum(W * lyapunov(A, Q))

    gA, gQ = jax.grad(scalar, argnums=(0, 1))(A, Q)
    for _ in range(3):
        dA = rng.standard_normal((n, n))
        dQ = rng.standard_normal((n, n))
        dQ = dQ + dQ.T
        # forward mode, full matrix output
        _, tA = jax.jvp(lambda A: lyapunov(A, Q), (A,), (dA,))
        assert rel_err(tA, central_difference(lambda A: lyapunov(A, Q), A, dA)) < 1e-5
        _, tQ = jax.jvp(lambda Q: lyapunov(A, Q), (Q,), (dQ,))
        assert rel_err(tQ, central_difference(lambda Q: lyapunov(A, Q), Q, dQ)) < 1e-5
        # reverse mode, checked along the directions
        fdA = central_difference(lambda A: scalar(A, Q), A, dA)
        assert rel_err(np.sum(np.asarray(gA) * dA), fdA) < 1e-5
        fdQ = central_difference(lambda Q: scalar(A, Q), Q, dQ)
        assert rel_err(np.sum(np.asarray(gQ) * dQ), fdQ) < 1e-5


def _gain_cases():
    P = scipy.linalg.solve_continuous_lyapunov(A_PAPER.T, -Q_PAPER)
    yield A_PAPER, B_AXIS, P
    rng = np.random.RandomState(3)
    while True:
        n, m = 3, 2
        A_k = random_hurwitz(rng, n)
        B = rng.standard_normal((n, m))
        P = random_spd(rng, n) * 0.3
        if float(correction_gain_margin(A_k, B, P)) > 0.1:
            yield A_k, B, P
            return


@pytest.mark.expensive
@pytest.mark.parametrize("case", list(_gain_cases()), ids=["paper", "random_n3_m2"])
def test_correction_gain_derivatives_match_finite_differences(case):
    A_k, B, P = case
    rng = np.random.RandomState(11)
    W = rng.standard_normal((B.shape[1], A_k.shape[0]))
    args = (A_k, B, P)

    def scalar(*a):
        return jnp.sum(W * correction_gain(*a))

    grads = jax.grad(scalar, argnums=(0, 1, 2))(*args)
    for i in range(3):
        for _ in range(2):
            d = rng.standard_normal(args[i].shape)

            def gain_i(x, i=i):
                a = list(args)
                a[i] = x
                return correction_gain(*a)

            _, t = jax.jvp(gain_i, (args[i],), (d,))
            assert rel_err(t, central_difference(gain_i, args[i], d)) < 1e-5
            fd = central_difference(lambda x, gain_i=gain_i: jnp.sum(W * gain_i(x)), args[i], d)
            assert rel_err(np.sum(np.asarray(grads[i]) * d), fd) < 1e-5


@pytest.mark.expensive
def test_end_to_end_gradient_through_lyapunov_and_gain():
    """d K_o / d(coefficients, q) through P = lyap(A_k, q I), forward and reverse."""

    def gain(theta):
        A_k = observer_error_matrix(theta[:2])
        P = lyapunov(A_k, theta[2] * jnp.eye(2))
        return correction_gain(A_k, jnp.asarray(B_AXIS), P)

    theta = np.array([48.0, 14.0, 20.0])
    J = jax.jacrev(gain)(theta)
    Jf = jax.jacfwd(gain)(theta)
    for i in range(3):
        e = np.eye(3)[i]
        fd = central_difference(gain, theta, e)
        assert rel_err(J[..., i], fd) < 1e-5
        assert rel_err(Jf[..., i], fd) < 1e-5


@pytest.mark.expensive
def test_margin_gradient_matches_finite_differences():
    def margin(theta):
        A_k = observer_error_matrix(theta[:2])
        P = lyapunov(A_k, theta[2] * jnp.eye(2))
        return correction_gain_margin(A_k, jnp.asarray(B_AXIS), P)

    theta = np.array([48.0, 14.0, 20.0])
    g = jax.grad(margin)(theta)
    for i in range(3):
        fd = central_difference(margin, theta, np.eye(3)[i])
        assert abs(g[i] - fd) < 1e-5 * max(1.0, abs(fd))


@pytest.mark.expensive
def test_jit_and_vmap():
    P = lyapunov(A_PAPER, Q_PAPER)
    K = correction_gain(A_PAPER, B_AXIS, P)

    @jax.jit
    def design(A_k):
        P = lyapunov(A_k, 20.0 * jnp.eye(2))
        return P, correction_gain(A_k, jnp.asarray(B_AXIS), P)

    Pj, Kj = design(jnp.asarray(A_PAPER))
    np.testing.assert_allclose(Pj, P, atol=1e-12)
    np.testing.assert_allclose(Kj, K, atol=1e-10)

    coeffs = np.array([[48.0, 14.0], [63.0, 16.0], [80.0, 18.0]])
    A_batch = observer_error_matrix(coeffs)
    assert A_batch.shape == (3, 2, 2)
    Pb, Kb = jax.vmap(design)(A_batch)
    assert Kb.shape == (3, 1, 2)
    for i in range(3):
        Pi = lyapunov(A_batch[i], Q_PAPER)
        np.testing.assert_allclose(Pb[i], Pi, atol=1e-10)
        np.testing.assert_allclose(Kb[i], correction_gain(A_batch[i], B_AXIS, Pi), atol=1e-9)
    # vmap of a reverse-mode gradient
    gb = jax.vmap(jax.grad(lambda A: jnp.sum(design(A)[1])))(A_batch)
    g0 = jax.grad(lambda A: jnp.sum(design(A)[1]))(A_batch[0])
    np.testing.assert_allclose(gb[0], g0, atol=1e-9)


# ----------------------------------------------------------------------------- validation


def test_lyapunov_bad_inputs():
    Q = np.eye(2)
    with pytest.raises(DesignError, match=r"not Hurwitz: largest eigenvalue real part 0\.3 >= 0"):
        lyapunov(np.array([[0.3, 0.0], [0.0, -1.0]]), Q)
    with pytest.raises(DesignError, match="not symmetric"):
        lyapunov(A_PAPER, np.array([[1.0, 0.5], [0.0, 1.0]]))
    with pytest.raises(DesignError, match=r"not positive definite: smallest eigenvalue -1"):
        lyapunov(A_PAPER, np.diag([2.0, -1.0]))
    with pytest.raises(DesignError, match="non-finite"):
        lyapunov(np.array([[np.nan, 1.0], [-48.0, -14.0]]), Q)
    with pytest.raises(DesignError, match="non-finite"):
        lyapunov(A_PAPER, np.array([[1.0, 0.0], [0.0, np.inf]]))
    with pytest.raises(DesignError, match=r"Q has shape \(3, 3\), expected \(2, 2\)"):
        lyapunov(A_PAPER, np.eye(3))
    with pytest.raises(DesignError, match="not square"):
        lyapunov(np.zeros((2, 3)), Q)
    with pytest.raises(DesignError, match="2-D"):
        lyapunov(np.zeros(2), Q)
    assert issubclass(DesignError, ValueError)


def test_correction_gain_bad_inputs():
    P = lyapunov(A_PAPER, Q_PAPER)
    with pytest.raises(DesignError, match="A_k is not Hurwitz"):
        correction_gain(np.array([[0.0, 1.0], [1.0, 0.0]]), B_AXIS, P)
    with pytest.raises(DesignError, match="non-finite"):
        correction_gain(A_PAPER, np.array([[np.nan], [1.0]]), P)
    with pytest.raises(DesignError, match=r"B has shape \(3, 1\)"):
        correction_gain(A_PAPER, np.zeros((3, 1)), P)
    with pytest.raises(DesignError, match=r"P has shape"):
        correction_gain(A_PAPER, B_AXIS, np.eye(3))
    with pytest.raises(DesignError, match="not a graph"):
        correction_gain(A_PAPER, np.zeros((2, 1)), P)


@pytest.mark.parametrize("q", [50.0, 100.0])
def test_correction_gain_infeasible(q):
    P = lyapunov(A_PAPER, q * np.eye(2))
    with pytest.raises(DesignError, match="no real stable solution"):
        correction_gain(A_PAPER, B_AXIS, P)
    assert float(jax.jit(correction_gain_margin)(A_PAPER, B_AXIS, P)) <= 0.0


def test_feasibility_functions_under_jit():
    feasible = jax.jit(lyapunov_feasible)
    margin = jax.jit(correction_gain_margin)
    assert bool(feasible(A_PAPER, Q_PAPER))
    assert not bool(feasible(np.array([[0.3, 0.0], [0.0, -1.0]]), Q_PAPER))
    assert not bool(feasible(A_PAPER, np.array([[1.0, 0.5], [0.0, 1.0]])))
    assert not bool(feasible(A_PAPER, np.diag([2.0, -1.0])))
    assert not bool(feasible(np.array([[np.nan, 1.0], [-48.0, -14.0]]), Q_PAPER))
    with pytest.raises(DesignError, match="shape"):
        feasible(A_PAPER, np.eye(3))

    P = lyapunov(A_PAPER, Q_PAPER)
    m = float(margin(A_PAPER, B_AXIS, P))
    # kept eigenvalues -0.0043, -6.45; dropped -7.546 = -K_o B
    np.testing.assert_allclose(m, 7.5463 - 6.4494, atol=1e-3)
    assert float(margin(A_PAPER, B_AXIS, lyapunov(A_PAPER, 100.0 * np.eye(2)))) <= 0.0
    assert float(margin(A_PAPER, np.array([[np.nan], [1.0]]), P)) == -np.inf
    # the margin changes sign between q = 20 and q = 100 (at q ~ 28.6)
    qs = np.array([20.0, 28.0, 29.0, 100.0])
    ms = jax.vmap(
        lambda q: correction_gain_margin(A_PAPER, B_AXIS, lyapunov(A_PAPER, q * jnp.eye(2)))
    )(qs)
    np.testing.assert_array_equal(np.asarray(ms) > 0, [True, True, False, False])


def test_observer_polynomial_helpers():
    np.testing.assert_allclose(coefficients_from_poles(-6.0, -8.0), [48.0, 14.0])
    np.testing.assert_allclose(coefficients_from_poles(-3.0, -4.0), [12.0, 7.0])
    np.testing.assert_allclose(
        coefficients_from_poles(np.array([-6.0, -3.0]), np.array([-8.0, -4.0])),
        [[48.0, 14.0], [12.0, 7.0]],
    )
    np.testing.assert_allclose(coefficients_from_poles(-1 + 2j, -1 - 2j), [5.0, 2.0])
    with pytest.raises(DesignError, match="conjugate"):
        coefficients_from_poles(-1 + 2j, -1 + 2j)
    np.testing.assert_array_equal(observer_error_matrix(np.array([12.0, 7.0])), [[0, 1], [-12, -7]])
    batch = observer_error_matrix(np.arange(12.0).reshape(2, 3, 2))
    assert batch.shape == (2, 3, 2, 2)
    np.testing.assert_array_equal(batch[1, 2], [[0, 1], [-10, -11]])
    with pytest.raises(DesignError, match=r"\(\.\.\., 2\)"):
        observer_error_matrix(np.zeros(3))
    # differentiable: d A_k / d c
    J = jax.jacfwd(observer_error_matrix)(jnp.array([48.0, 14.0]))
    np.testing.assert_array_equal(J[1, 0], [-1.0, 0.0])
    np.testing.assert_array_equal(J[1, 1], [0.0, -1.0])
