"""Derived gains of the disturbance observer: P from Lyapunov, K_o from Eq. (5).

The observer error e' = A_k e + B e_do with the update law (3), e_do' = -B^T P e, needs P solving
A_k^T P + P A_k = -Q; the correction (4), d_hat = d_hat_o - K_o e, needs K_o solving the algebraic
Riccati-type equation (5) = (A7), K_o A_k + K_o B K_o + B^T P = 0, at the asymptotically stable
equilibrium of the flow (A6). docs/conventions.md#k_o-root gives the invariant-subspace method
used here, and docs/conventions.md#existence shows that a real stable solution need not exist.
Everything is pure JAX: differentiable (implicit differentiation), jit- and vmap-safe; inputs are
validated when they are concrete.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = [
    "DesignError",
    "coefficients_from_poles",
    "correction_gain",
    "correction_gain_margin",
    "lyapunov",
    "lyapunov_feasible",
    "observer_error_matrix",
]

# Relative tolerances of the concrete-input checks.
_SYM_RTOL = 1e-10  # |Q - Q^T| <= _SYM_RTOL * max(1, max|Q|)
_MARGIN_RTOL = 1e-8  # Eq. (5) infeasible when margin <= _MARGIN_RTOL * max(1, max|eig(H)|)
_GRAPH_RCOND = 1e-12  # the kept invariant subspace must be a graph over e: rcond(V1) above this
_NEWTON_STEPS = 2  # Newton (Sylvester) polishing steps after the eigenvector solve


class DesignError(ValueError):
    """Invalid or infeasible input to a gain design (raised for concrete inputs only)."""


# ----------------------------------------------------------------------------- helpers


def _is_concrete(*xs: object) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def _as_float(*xs: object) -> list[jax.Array]:
    arrs = [jnp.asarray(x) for x in xs]
    dtype = jnp.result_type(float, *arrs)
    return [a.astype(dtype) for a in arrs]


def _check_matrix(name: str, x: jax.Array, rows: int | None = None, cols: int | None = None):
    if x.ndim != 2:
        raise DesignError(f"{name} must be a matrix (2-D), got shape {tuple(x.shape)}")
    if (rows is not None and x.shape[0] != rows) or (cols is not None and x.shape[1] != cols):
        want = (rows if rows is not None else "*", cols if cols is not None else "*")
        raise DesignError(f"{name} has shape {tuple(x.shape)}, expected ({want[0]}, {want[1]})")


def _check_square(name: str, x: jax.Array) -> int:
    _check_matrix(name, x)
    if x.shape[0] != x.shape[1]:
        raise DesignError(f"{name} is not square: shape {tuple(x.shape)}")
    return x.shape[0]


def _check_finite(**named: jax.Array) -> None:
    for name, x in named.items():
        if not np.all(np.isfinite(np.asarray(x))):
            raise DesignError(f"{name} has non-finite entries (NaN or inf)")


def _check_hurwitz(name: str, x: jax.Array) -> None:
    top = float(np.max(np.linalg.eigvals(np.asarray(x)).real))
    if top >= 0.0:
        raise DesignError(f"{name} is not Hurwitz: largest eigenvalue real part {top:.6g} >= 0")


def _sanitize(x: jax.Array) -> jax.Array:
    """Replace non-finite entries by 0 so that LAPACK never sees them (jit path)."""
    return jnp.where(jnp.isfinite(x), x, jnp.zeros_like(x))


# ----------------------------------------------------------------------------- Lyapunov


def _lyap_kron(A: jax.Array) -> jax.Array:
    """Row-major vectorisation of X -> A^T X + X A: kron(A^T, I) + kron(I, A^T)."""
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    return jnp.kron(A.T, eye) + jnp.kron(eye, A.T)


@jax.jit
def _lyapunov_impl(A: jax.Array, Q: jax.Array) -> jax.Array:
    n = A.shape[0]
    A_c = lax.stop_gradient(A)

    def matvec(X):
        return A.T @ X + X @ A

    def solve(_, b):
        return jnp.linalg.solve(_lyap_kron(A_c), b.reshape(-1)).reshape(n, n)

    def transpose_solve(_, b):
        return jnp.linalg.solve(_lyap_kron(A_c).T, b.reshape(-1)).reshape(n, n)

    P = lax.custom_linear_solve(matvec, -Q, solve, transpose_solve)
    return 0.5 * (P + P.T)


def lyapunov(A: jax.Array, Q: jax.Array) -> jax.Array:
    """Solve the continuous Lyapunov equation A^T P + P A = -Q for P.

    The forward solve is a dense linear solve of the n^2 x n^2 Kronecker form
    (kron(A^T, I) + kron(I, A^T)) vec(P) = -vec(Q): simple and exact, but O(n^6), so meant for
    n <= ~10 (per-axis observers here have n = 2). Derivatives come from the implicit function
    theorem via ``jax.lax.custom_linear_solve`` with matvec X -> A^T X + X A (and its transpose
    Y -> A Y + Y A^T for reverse mode): the tangent solves A^T dP + dP A = -dQ - dA^T P - P dA
    rather than differentiating through the LU factorisation. The result is symmetrised,
    (P + P^T) / 2, which is exact for symmetric Q; for a non-symmetric Q it equals the solution
    for (Q + Q^T) / 2, and the derivatives are those of that symmetrised map.

    When the inputs are concrete (not JAX tracers) they are validated and a ``DesignError`` is
    raised if A is not square, shapes mismatch, an entry is non-finite, A is not Hurwitz, or Q is
    not symmetric positive definite. Under ``jit``/``grad``/``vmap`` only the (static) shape
    checks run; use ``lyapunov_feasible`` to check the rest.

    Args:
        A: (n, n) Hurwitz matrix (here the observer error matrix A_k).
        Q: (n, n) symmetric positive definite matrix.

    Returns:
        P: (n, n) symmetric positive definite solution.
    """
    A, Q = _as_float(A, Q)
    n = _check_square("A", A)
    _check_matrix("Q", Q, n, n)
    if _is_concrete(A, Q):
        _check_finite(A=A, Q=Q)
        _check_hurwitz("A", A)
        _check_spd("Q", Q)

    return _lyapunov_impl(A, Q)


def _check_spd(name: str, Q: jax.Array) -> None:
    q = np.asarray(Q)
    scale = max(1.0, float(np.max(np.abs(q))))
    asym = float(np.max(np.abs(q - q.T)))
    if asym > _SYM_RTOL * scale:
        raise DesignError(f"{name} is not symmetric: max |{name} - {name}^T| = {asym:.3g}")
    smallest = float(np.min(np.linalg.eigvalsh(0.5 * (q + q.T))))
    if smallest <= 0.0:
        raise DesignError(
            f"{name} is not positive definite: smallest eigenvalue {smallest:.6g} <= 0"
        )


def lyapunov_feasible(A: jax.Array, Q: jax.Array) -> jax.Array:
    """Whether ``lyapunov(A, Q)`` has a valid input, as a jit-safe boolean.

    True iff every entry is finite, A is Hurwitz (all eigenvalue real parts < 0), and Q is
    symmetric (to a relative 1e-10) with all eigenvalues > 0. Shapes must still match (they are
    static, so a mismatch raises ``DesignError`` even under ``jit``).

    Args:
        A: (n, n) matrix.
        Q: (n, n) matrix.

    Returns:
        Boolean scalar array.
    """
    A, Q = _as_float(A, Q)
    n = _check_square("A", A)
    _check_matrix("Q", Q, n, n)
    return _lyapunov_feasible_impl(A, Q)


@jax.jit
def _lyapunov_feasible_impl(A: jax.Array, Q: jax.Array) -> jax.Array:
    finite = jnp.all(jnp.isfinite(A)) & jnp.all(jnp.isfinite(Q))
    A, Q = _sanitize(A), _sanitize(Q)
    hurwitz = jnp.max(jnp.linalg.eigvals(A).real) < 0.0
    scale = jnp.maximum(1.0, jnp.max(jnp.abs(Q)))
    symmetric = jnp.max(jnp.abs(Q - Q.T)) <= _SYM_RTOL * scale
    spd = jnp.min(jnp.linalg.eigvalsh(0.5 * (Q + Q.T))) > 0.0
    return finite & hurwitz & symmetric & spd


# ----------------------------------------------------------------------------- Eq. (5)


def estimator_error_system(A_k: jax.Array, B: jax.Array, P: jax.Array) -> jax.Array:
    """Estimator error system matrix H = [[A_k, B], [-B^T P, 0]], (n+m, n+m)."""
    m = B.shape[1]
    top = jnp.concatenate([A_k, B], axis=1)
    bottom = jnp.concatenate([-B.T @ P, jnp.zeros((m, m), dtype=B.dtype)], axis=1)
    return jnp.concatenate([top, bottom], axis=0)


def _residual(K: jax.Array, A_k: jax.Array, B: jax.Array, P: jax.Array) -> jax.Array:
    """F(K) = K A_k + K B K + B^T P, (m, n)."""
    return K @ A_k + K @ B @ K + B.T @ P


def _jacobian_kron(K: jax.Array, A_k: jax.Array, B: jax.Array) -> jax.Array:
    """Row-major Kronecker form of d -> d (A_k + B K) + (K B) d, (m n, m n)."""
    n, m = B.shape
    X = A_k + B @ K
    return jnp.kron(jnp.eye(m, dtype=K.dtype), X.T) + jnp.kron(K @ B, jnp.eye(n, dtype=K.dtype))


def _sorted_eig(H: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Eigenvalues and eigenvectors of H, sorted by descending real part."""
    w, V = jnp.linalg.eig(H)
    order = jnp.argsort(-w.real)
    return w[order], V[:, order]


def _margin_from_eigvals(w: jax.Array, n: int) -> jax.Array:
    r = jnp.sort(w.real)[::-1]
    return r[n - 1] - r[n]


def _solve_eq5(A_k: jax.Array, B: jax.Array, P: jax.Array) -> jax.Array:
    """Forward solve: invariant subspace of the n slowest eigenvalues, then Newton polishing."""
    n = A_k.shape[0]
    _, V = _sorted_eig(estimator_error_system(A_k, B, P))
    V1, V2 = V[:n, :n], V[n:, :n]
    # K = V2 V1^{-1}  <=>  V1^T K^T = V2^T
    K = jnp.linalg.solve(V1.T, V2.T).T.real.astype(A_k.dtype)
    for _ in range(_NEWTON_STEPS):
        J = _jacobian_kron(K, A_k, B)
        d = jnp.linalg.solve(J, -_residual(K, A_k, B, P).reshape(-1)).reshape(K.shape)
        K = K + d
    return K


@jax.jit
def _correction_gain_impl(A_k: jax.Array, B: jax.Array, P: jax.Array) -> jax.Array:
    n, m = B.shape
    params = tuple(lax.stop_gradient(x) for x in (A_k, B, P))

    def f(K):
        return _residual(K, A_k, B, P)

    def solve(_, __):
        return _solve_eq5(*params)

    def tangent_solve(g, y):
        J = jax.jacfwd(g)(jnp.zeros_like(y)).reshape(m * n, m * n)
        return jnp.linalg.solve(J, y.reshape(-1)).reshape(y.shape)

    return lax.custom_root(f, jnp.zeros((m, n), dtype=A_k.dtype), solve, tangent_solve)


def correction_gain(A_k: jax.Array, B: jax.Array, P: jax.Array) -> jax.Array:
    """Correction gain K_o of Eq. (4), the stable solution of Eq. (5) = (A7).

    Solves K_o A_k + K_o B K_o + B^T P = 0 for the asymptotically stable equilibrium of the flow
    (A6), K' = -(K A_k + K B K + B^T P) (docs/conventions.md#k_o-root).

    Method. With e_do = K e on the estimator error system d/dt [e; e_do] = H [e; e_do],
    H = [[A_k, B], [-B^T P, 0]], the graph {(e, K e)} is an n-dimensional invariant subspace of H.
    With T = [[I, 0], [K, I]], T^{-1} H T = [[A_k + B K, B], [0, -K B]], so
    eig(H) = eig(A_k + B K) ∪ eig(-K B). The Jacobian of F(K) = K A_k + K B K + B^T P is
    d -> d (A_k + B K) + (K B) d, with eigenvalues λ_i(A_k + B K) + μ_j(K B); the equilibrium is
    asymptotically stable for (A6) iff all of them have positive real part, i.e. iff every kept
    eigenvalue of H (those of A_k + B K) lies strictly right of every dropped one (those of -K B).
    So K = Re(V2 V1^{-1}), where [V1; V2] spans the eigenvectors of the n eigenvalues of H with
    the largest real parts (the slowest), followed by Newton steps (Sylvester solves in Kronecker
    form) that bring the residual to machine precision. A real stable solution exists iff the
    margin Re λ_n - Re λ_{n+1} (eigenvalues sorted by descending real part) is > 0 and V1 is
    invertible; a complex-conjugate pair split by the cut gives margin 0, i.e. no real solution.
    ``jnp.linalg.eig`` is used, which is implemented on CPU.

    Gradients: implicit differentiation through ``jax.lax.custom_root``: the tangent solves the
    linearised (Sylvester) equation d (A_k + B K) + (K B) d = -dF by a dense Kronecker solve
    (mn x mn), so forward (``jax.jvp``) and reverse (``jax.grad``/``jax.vjp``) modes both work,
    and ``jit``/``vmap`` are supported.

    When the inputs are concrete, a ``DesignError`` is raised on mismatched shapes, non-finite
    entries, a non-Hurwitz A_k, a margin <= 1e-8 * max(1, max|eig(H)|) ("no real stable
    solution"), or an ill-conditioned V1. Under transformations use ``correction_gain_margin``.

    Args:
        A_k: (n, n) observer error matrix (Hurwitz).
        B: (n, m) disturbance input matrix.
        P: (n, n) Lyapunov matrix of the update law (3), usually ``lyapunov(A_k, Q)``.

    Returns:
        K_o: (m, n) correction gain.
    """
    A_k, B, P = _as_float(A_k, B, P)
    n = _check_square("A_k", A_k)
    _check_matrix("B", B, rows=n)
    m = B.shape[1]
    if m < 1:
        raise DesignError(f"B must have at least one column, got shape {tuple(B.shape)}")
    _check_matrix("P", P, n, n)
    if _is_concrete(A_k, B, P):
        _check_eq5(A_k, B, P)

    return _correction_gain_impl(A_k, B, P)


def _check_eq5(A_k: jax.Array, B: jax.Array, P: jax.Array) -> None:
    _check_finite(A_k=A_k, B=B, P=P)
    _check_hurwitz("A_k", A_k)
    n = A_k.shape[0]
    H = np.asarray(estimator_error_system(A_k, B, P))
    w, V = np.linalg.eig(H)
    order = np.argsort(-w.real, kind="stable")
    w, V = w[order], V[:, order]
    margin = float(w[n - 1].real - w[n].real)
    scale = max(1.0, float(np.max(np.abs(w))))
    if margin <= _MARGIN_RTOL * scale:
        raise DesignError(
            "Eq. (5) has no real stable solution: the n slowest eigenvalues of the estimator "
            f"error system are not separated from the rest (margin {margin:.3g}; "
            f"Re λ_n = {w[n - 1].real:.6g}, Re λ_n+1 = {w[n].real:.6g})"
        )
    V1 = V[:n, :n]
    sv = np.linalg.svd(V1, compute_uv=False)
    if sv[-1] <= _GRAPH_RCOND * sv[0]:
        raise DesignError(
            "Eq. (5) has no stable solution: the invariant subspace of the n slowest eigenvalues "
            f"is not a graph e_do = K e (rcond of V1 {sv[-1] / sv[0]:.3g})"
        )


def correction_gain_margin(A_k: jax.Array, B: jax.Array, P: jax.Array) -> jax.Array:
    """Feasibility margin of Eq. (5): Re λ_n - Re λ_{n+1} of H = [[A_k, B], [-B^T P, 0]].

    Eigenvalues are sorted by descending real part; > 0 means a real, asymptotically stable
    solution of Eq. (5) exists (generically; see ``correction_gain``), <= 0 that none does.
    Jit- and vmap-safe, differentiable where the two eigenvalues involved are simple, so a tuner
    can use it as a constraint or barrier. Returns -inf for non-finite input. It does not check
    that A_k is Hurwitz (``lyapunov_feasible`` does).

    Args:
        A_k: (n, n) observer error matrix.
        B: (n, m) disturbance input matrix.
        P: (n, n) Lyapunov matrix.

    Returns:
        Scalar margin (units of 1/time).
    """
    A_k, B, P = _as_float(A_k, B, P)
    n = _check_square("A_k", A_k)
    _check_matrix("B", B, rows=n)
    _check_matrix("P", P, n, n)
    return _margin_impl(A_k, B, P)


@jax.jit
def _margin_impl(A_k: jax.Array, B: jax.Array, P: jax.Array) -> jax.Array:
    n = A_k.shape[0]
    finite = jnp.all(jnp.isfinite(A_k)) & jnp.all(jnp.isfinite(B)) & jnp.all(jnp.isfinite(P))
    H = estimator_error_system(_sanitize(A_k), _sanitize(B), _sanitize(P))
    margin = _margin_from_eigvals(jnp.linalg.eigvals(H), n)
    return jnp.where(finite, margin, -jnp.inf)


# ----------------------------------------------------------------------------- observer polynomial


def observer_error_matrix(coefficients: jax.Array) -> jax.Array:
    """Per-axis observer error matrix A_k = A - K of the double integrator.

    For the observer polynomial s^2 + c1 s + c0, i.e. A = [[0, 1], [0, 0]] and observer gain
    K = [[0, 0], [c0, c1]], A_k = [[0, 1], [-c0, -c1]].

    Args:
        coefficients: (..., 2) array [c0, c1]; leading dimensions are batch dimensions.

    Returns:
        A_k: (..., 2, 2).
    """
    (c,) = _as_float(coefficients)
    if c.ndim < 1 or c.shape[-1] != 2:
        raise DesignError(f"coefficients must have shape (..., 2) [c0, c1], got {tuple(c.shape)}")
    c0, c1 = c[..., 0], c[..., 1]
    row0 = jnp.stack([jnp.zeros_like(c0), jnp.ones_like(c0)], axis=-1)
    row1 = jnp.stack([-c0, -c1], axis=-1)
    return jnp.stack([row0, row1], axis=-2)


def coefficients_from_poles(p1: jax.Array, p2: jax.Array) -> jax.Array:
    """Coefficients [c0, c1] of (s - p1)(s - p2) = s^2 + c1 s + c0, i.e. [p1 p2, -(p1 + p2)].

    Meant for real poles (poles -6, -8 give [48, 14]); a complex-conjugate pair is accepted and
    gives the real coefficients (a concrete non-conjugate complex pair raises ``DesignError``).

    Args:
        p1: pole, scalar or array (...).
        p2: pole, same shape as p1 (or broadcastable to it).

    Returns:
        (..., 2) array [c0, c1].
    """
    p1, p2 = jnp.broadcast_arrays(jnp.asarray(p1), jnp.asarray(p2))
    coeffs = jnp.stack([p1 * p2, -(p1 + p2)], axis=-1)
    if jnp.iscomplexobj(coeffs):
        if _is_concrete(coeffs):
            imag = float(np.max(np.abs(np.asarray(coeffs).imag), initial=0.0))
            scale = max(1.0, float(np.max(np.abs(np.asarray(coeffs)), initial=0.0)))
            if imag > 1e-12 * scale:
                raise DesignError(
                    f"poles are complex but not a conjugate pair (imaginary part {imag:.3g})"
                )
        coeffs = coeffs.real
    (coeffs,) = _as_float(coeffs)
    return coeffs
