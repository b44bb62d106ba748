"""Every number that docs/conventions.md quotes, computed by the project's own code.

.venv/bin/python docs/conventions_numbers.py
"""

import itertools

import numpy as np

from tuning import runtime

runtime.use_float64()

import jax.numpy as jnp  # noqa: E402 - after float64 is on

from dobjax import design, paper  # noqa: E402
from dobjax.design import _jacobian_kron, _residual, estimator_error_system  # noqa: E402


def main() -> None:
    c = design.coefficients_from_poles(*paper.DOB_OBSERVER_POLES)
    A_k = design.observer_error_matrix(c)
    B = jnp.array([[0.0], [1.0]])
    P = design.lyapunov(A_k, paper.DOB_Q_SCALE * jnp.eye(2))
    K_o = design.correction_gain(A_k, B, P)
    print(f"[k_o-root] poles {paper.DOB_OBSERVER_POLES}: A_k = {np.asarray(A_k).tolist()}")
    print(
        f"[k_o-root] P = lyap(A_k, {paper.DOB_Q_SCALE} I) = {np.round(np.asarray(P), 4).tolist()}"
    )
    print(f"[k_o-root] correction_gain: K_o = {np.round(np.asarray(K_o), 4).tolist()}")

    H = np.asarray(estimator_error_system(A_k, B, P))
    w, V = np.linalg.eig(H)
    print(f"[k_o-root] eigenvalues of H = [[A_k, B], [-B^T P, 0]]: {np.round(np.sort(w.real), 4)}")
    for pair in itertools.combinations(range(3), 2):  # every real solution: a 2-eigenvalue subspace
        V1, V2 = V[:2, list(pair)], V[2:, list(pair)]
        K = np.linalg.solve(V1.T, V2.T).T.real
        F = float(np.abs(np.asarray(_residual(jnp.asarray(K), A_k, B, P))).max())
        J = np.linalg.eigvals(np.asarray(_jacobian_kron(jnp.asarray(K), A_k, B))).real
        print(
            f"[k_o-root] subspace of {np.round(np.sort(w[list(pair)].real), 4)}: "
            f"K = {np.round(K.ravel(), 5)}, |F(K)| = {F:.0e}, eigenvalues of dF: "
            f"{np.round(np.sort(J), 4)}, -K B = {-K[0, 1]:.4f}"
        )
    print(f"[k_o-root] uncorrected estimation law: time constant {-1 / w.real.max():.0f} s")

    # Flow (A6) from K_o(0) = 0 (explicit Euler, small step): it leaves every bound.
    K, h = np.zeros((1, 2)), 1e-4
    Aa, Bb, Pp = (np.asarray(x) for x in (A_k, B, P))
    for i in range(200_000):
        K = K - h * (K @ Aa + K @ Bb @ K + Bb.T @ Pp)
        if not np.all(np.abs(K) < 1e6):
            print(f"[k_o-root] flow (A6) from K_o(0) = 0: |K| > 1e6 at t = {i * h:.3f} s")
            break
    else:
        print(f"[k_o-root] flow (A6) from K_o(0) = 0: K(20 s) = {K.ravel()}")

    lo, hi = paper.DOB_Q_SCALE, 100.0
    for _ in range(50):  # the largest q of Q = q I with a real stable K_o, by bisection
        mid = 0.5 * (lo + hi)
        P_q = design.lyapunov(A_k, mid * jnp.eye(2))
        lo, hi = (mid, hi) if float(design.correction_gain_margin(A_k, B, P_q)) > 0 else (lo, mid)
    print(f"[existence] margin at q = 20: {float(design.correction_gain_margin(A_k, B, P)):.4f}")
    print(f"[existence] Q = q I has a real stable K_o for q < {lo:.3f}")

    T, N = paper.TRUE_PARAMS, paper.NOMINAL_PARAMS
    print(f"[lumped-disturbance] true alpha_m / (M l^2) at l = 1: {T.alpha_m / T.M:.4f}")
    print(f"[lumped-disturbance] true / nominal input gain: {T.alpha_m / N.alpha_m:.2f}")
    obs = np.asarray(paper.adaptive_gains().observer)[0]
    print(f"[adaptive] observer {obs.tolist()}: poles {np.sort(np.roots([1.0, obs[1], obs[0]]))}")
    print(
        f"[not-given] g = {T.g}, horizon {paper.HORIZON} s, dt {paper.DT} s, "
        f"adaptive dt {paper.DT_ADAPTIVE} s"
    )


if __name__ == "__main__":
    main()
