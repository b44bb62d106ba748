"""Independent implementations of the DOB closed loop, for the benchmark (``dobjax bench``).

The closed loop of the paper's DOB (default options of :func:`dobjax.controllers.dob`: with the
correction, observer driven by the uncorrected estimate, computed-torque nominal inverse, steady
``K_o``) is written here again from the equations, not from dobjax's code:

- arm (Section 4.1, :mod:`dobjax.plant`), per scenario true parameters ``p`` and nominal ``n``:
  ``phi'' = alpha_m u1/(M l^2) - (alpha_f/(M l^2) + 2 l'/l) phi' - alpha_s/(M l^2) phi
  - g/l sin(phi) - d1`` and ``l'' = k_m u2/M - k_f/M l' - (k_s/M - phi'^2) l + g cos(phi) - d2``;
- DOB per axis (:mod:`dobjax.controllers.dob`), ``e = x_hat - [q, q']``:
  ``d_hat = d_hat_o - K_o e``, ``v = q_d'' - k_v (q' - q_d') - k_p (q - q_d) - d_hat``,
  ``u = (v - f_n) / b_n``, ``x_hat' = [q_hat', v + d_hat_o - c0 e_0 - c1 e_1]``,
  ``d_hat_o' = -P[1, :] e``;
- reference ``q_d = offset + a sin(2 pi f t + phase)``, disturbance
  ``d = bias + sum_j a_j sin(2 pi f_j t + phase_j)`` (:mod:`dobjax.scenario`).

The closed-loop state is 10 numbers per scenario, rows of a structure-of-arrays ``(10, B)``:
the plant ``[phi, phi', l, l']``, the observer ``[q_hat, q_hat']`` of phi then of l, and
``d_hat_o`` of phi and l. Three integrators of it:

- :func:`numpy_rk4`: classical RK4 in numpy, vectorised over the batch;
- :func:`solve_ivp_dop853`: ``scipy.integrate.solve_ivp`` (DOP853) on one scenario, with a
  scalar field in plain Python floats, evaluated at the step instants;
- :func:`diffrax_rk4`: diffrax with a classical RK4 tableau stepping exactly to the step
  instants, ``jax.vmap`` over the batch (diffrax is imported only here, and is optional).

The data (:class:`LoopData`) is taken from dobjax's pytrees once, before any time loop; nothing
of dobjax runs inside a baseline's loop.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import numpy as np

TWO_PI = 2.0 * math.pi
PARAM_NAMES = ("M", "alpha_m", "alpha_s", "alpha_f", "k_m", "k_s", "k_f", "g")
STATE_SIZE = 10


class LoopData(NamedTuple):
    """Everything the closed loop needs; the batch is the LAST axis of every field."""

    p: tuple  # true plant parameters, PARAM_NAMES order, each (B,)
    n: tuple  # nominal model parameters, PARAM_NAMES order, each (B,)
    ref: tuple  # (offset, amplitude, frequency, phase), each (2, B)
    dist: tuple  # (bias (2, B), amplitude, frequency, phase (2, J, B))
    x0: Any  # (4, B) initial plant state
    kv: Any  # (2, B) velocity gains of phi and l
    kp: Any  # (2, B) position gains
    c: Any  # (2, 2, B) observer coefficients [c0, c1] per axis
    p_row: Any  # (2, 2, B) second row of P per axis
    K_o: Any  # (2, 2, B) correction gain per axis


def loop_data(scenarios, gains, model) -> LoopData:
    """Converts a batch of dobjax scenarios (leading batch axis), DOB gains (unbatched) and the
    nominal model's :class:`~dobjax.plant.ArmParams` into numpy :class:`LoopData`."""
    sp = scenarios.params
    B = int(np.shape(np.asarray(sp.M))[0])

    def batch_last(a, lead_shape=()):
        a = np.asarray(a, dtype=float)
        a = np.broadcast_to(a, (B, *lead_shape)) if a.shape != (B, *lead_shape) else a
        return np.ascontiguousarray(np.moveaxis(a, 0, -1))

    def unbatched(a):
        a = np.asarray(a, dtype=float)
        return np.ascontiguousarray(np.broadcast_to(a[..., None], (*a.shape, B)))

    p = tuple(batch_last(getattr(sp, name)) for name in PARAM_NAMES)
    n = tuple(unbatched(getattr(model, name)) for name in PARAM_NAMES)
    r = scenarios.reference
    ref = tuple(
        batch_last(getattr(r, f), (2,)) for f in ("offset", "amplitude", "frequency", "phase")
    )
    d = scenarios.disturbance
    J = np.shape(np.asarray(d.amplitude))[-1]
    harmonics = (batch_last(getattr(d, f), (2, J)) for f in ("amplitude", "frequency", "phase"))
    dist = (batch_last(d.bias, (2,)), *harmonics)
    off, amp, freq, ph = ref
    w = TWO_PI * freq
    q0 = off + amp * np.sin(ph)
    dq0 = amp * w * np.cos(ph)
    x0 = np.stack([q0[0], dq0[0], q0[1], dq0[1]]) + batch_last(scenarios.initial_offset, (4,))
    k = np.asarray(gains.k, dtype=float)
    return LoopData(
        p=p,
        n=n,
        ref=ref,
        dist=dist,
        x0=x0,
        kv=unbatched(k[[0, 2]]),
        kp=unbatched(k[[1, 3]]),
        c=unbatched(gains.observer),
        p_row=unbatched(np.asarray(gains.P, dtype=float)[:, 1, :]),
        K_o=unbatched(gains.K_o),
    )


def select(data: LoopData, index) -> LoopData:
    """The scenarios ``index`` (a slice or index array) of ``data``, batch axis kept."""
    import jax

    return jax.tree.map(lambda a: np.ascontiguousarray(a[..., index]), data)


def initial_state(data: LoopData, xp=np):
    """The closed-loop state at t = 0, (10, B): observers at the plant state, estimates zero."""
    x0 = xp.asarray(data.x0)
    zero = xp.zeros_like(x0[:2])
    return xp.concatenate([x0, x0, zero], axis=0)


def field(data: LoopData, t, y, xp=np):
    """The closed-loop vector field ``y' = F(t, y)`` for ``y`` of shape (10, *batch).

    Written with the array module ``xp`` (numpy, or jax.numpy for diffrax); every field of
    ``data`` carries the same trailing batch shape as ``y`` (or none, under ``jax.vmap``).
    """
    phi, dphi, l, dl = y[0], y[1], y[2], y[3]
    q = xp.stack([phi, l])
    dq = xp.stack([dphi, dl])
    e0 = xp.stack([y[4], y[6]]) - q
    e1 = xp.stack([y[5], y[7]]) - dq
    d_hat_o = y[8:10]

    off, amp, freq, ph = data.ref
    w = TWO_PI * freq
    arg = w * t + ph
    s, c = xp.sin(arg), xp.cos(arg)
    q_d = off + amp * s
    dq_d = amp * w * c
    ddq_d = -amp * w * w * s
    bias, d_amp, d_freq, d_ph = data.dist
    d = bias + xp.sum(d_amp * xp.sin(TWO_PI * d_freq * t + d_ph), axis=1)

    d_hat = d_hat_o - (data.K_o[:, 0] * e0 + data.K_o[:, 1] * e1)
    v = ddq_d - data.kv * (dq - dq_d) - data.kp * (q - q_d) - d_hat

    sin_phi, cos_phi = xp.sin(phi), xp.cos(phi)
    inv_l, l2 = 1.0 / l, l * l

    def drift(par):
        M, _, a_s, a_f, _, k_s, k_f, g = par
        ml2 = M * l2
        f_phi = -(a_f / ml2 + 2.0 * dl * inv_l) * dphi - a_s / ml2 * phi - g * inv_l * sin_phi
        f_l = -k_f / M * dl - (k_s / M - dphi * dphi) * l + g * cos_phi
        return f_phi, f_l, par[1] / ml2, par[4] / M

    fn_phi, fn_l, bn_phi, bn_l = drift(data.n)
    u1 = (v[0] - fn_phi) / bn_phi
    u2 = (v[1] - fn_l) / bn_l
    f_phi, f_l, b_phi, b_l = drift(data.p)
    ddphi = b_phi * u1 + f_phi - d[0]
    ddl = b_l * u2 + f_l - d[1]

    c0, c1 = data.c[:, 0], data.c[:, 1]
    dqh_dot = v + d_hat_o - c0 * e0 - c1 * e1
    d_hat_o_dot = -(data.p_row[:, 0] * e0 + data.p_row[:, 1] * e1)
    return xp.stack(
        [dphi, ddphi, dl, ddl, y[5], dqh_dot[0], y[7], dqh_dot[1], d_hat_o_dot[0], d_hat_o_dot[1]]
    )


def estimate(data: LoopData, y, xp=np):
    """The corrected estimate ``d_hat`` (what dobjax records as the DOB's estimate), (2, ...)."""
    e0 = xp.stack([y[4] - y[0], y[6] - y[2]])
    e1 = xp.stack([y[5] - y[1], y[7] - y[3]])
    K_o = data.K_o
    if y.ndim == 3:  # (10, N+1, B): the gains need the time axis
        K_o = K_o[:, :, None]
    return y[8:10] - (K_o[:, 0] * e0 + K_o[:, 1] * e1)


def numpy_rk4(data: LoopData, *, horizon: float, dt: float, record: bool = False):
    """Classical RK4 of the closed loop in numpy, the whole batch per step.

    Returns the final state (10, B), or with ``record`` every step's state (10, N+1, B).
    """
    n = _num_steps(horizon, dt)
    y = initial_state(data)
    ys = [y] if record else None
    h2, h6, h3 = 0.5 * dt, dt / 6.0, dt / 3.0
    for k in range(n):
        t = k * dt
        k1 = field(data, t, y)
        k2 = field(data, t + h2, y + h2 * k1)
        k3 = field(data, t + h2, y + h2 * k2)
        k4 = field(data, t + dt, y + dt * k3)
        y = y + h6 * k1 + h3 * k2 + h3 * k3 + h6 * k4
        if record:
            ys.append(y)
    return np.stack(ys, axis=1) if record else y


def _scalar_field(data: LoopData):
    """The closed-loop field of one scenario (batch size 1) in Python floats, for solve_ivp."""
    M, am, a_s, a_f, km, k_s, k_f, g = (float(v[0]) for v in data.p)
    Mn, amn, asn, afn, kmn, ksn, kfn, gn = (float(v[0]) for v in data.n)
    off, amp, freq, ph = (np.asarray(a)[:, 0].tolist() for a in data.ref)
    w = [TWO_PI * f for f in freq]
    bias = data.dist[0][:, 0].tolist()
    harm = [
        list(zip(*(np.asarray(a)[i, :, 0].tolist() for a in data.dist[1:]), strict=True))
        for i in range(2)
    ]
    kv, kp = data.kv[:, 0].tolist(), data.kp[:, 0].tolist()
    c = data.c[:, :, 0].tolist()
    pr = data.p_row[:, :, 0].tolist()
    Ko = data.K_o[:, :, 0].tolist()
    sin, cos = math.sin, math.cos

    def f(t, y):
        phi, dphi, l, dl, qh0, dqh0, qh1, dqh1, dho0, dho1 = y.tolist()
        e00, e01 = qh0 - phi, dqh0 - dphi
        e10, e11 = qh1 - l, dqh1 - dl
        a0, a1 = w[0] * t + ph[0], w[1] * t + ph[1]
        s0, s1 = sin(a0), sin(a1)
        v0 = (
            -amp[0] * w[0] * w[0] * s0
            - kv[0] * (dphi - amp[0] * w[0] * cos(a0))
            - kp[0] * (phi - off[0] - amp[0] * s0)
            - (dho0 - Ko[0][0] * e00 - Ko[0][1] * e01)
        )
        v1 = (
            -amp[1] * w[1] * w[1] * s1
            - kv[1] * (dl - amp[1] * w[1] * cos(a1))
            - kp[1] * (l - off[1] - amp[1] * s1)
            - (dho1 - Ko[1][0] * e10 - Ko[1][1] * e11)
        )
        d0 = bias[0] + sum(a * sin(TWO_PI * fr * t + p) for a, fr, p in harm[0])
        d1 = bias[1] + sum(a * sin(TWO_PI * fr * t + p) for a, fr, p in harm[1])
        sp, cp = sin(phi), cos(phi)
        l2 = l * l
        fn0 = -(afn / (Mn * l2) + 2.0 * dl / l) * dphi - asn / (Mn * l2) * phi - gn / l * sp
        fn1 = -kfn / Mn * dl - (ksn / Mn - dphi * dphi) * l + gn * cp
        u1 = (v0 - fn0) * (Mn * l2) / amn
        u2 = (v1 - fn1) * Mn / kmn
        ddphi = (
            am / (M * l2) * u1
            - (a_f / (M * l2) + 2.0 * dl / l) * dphi
            - a_s / (M * l2) * phi
            - g / l * sp
            - d0
        )
        ddl = km / M * u2 - k_f / M * dl - (k_s / M - dphi * dphi) * l + g * cp - d1
        return [
            dphi,
            ddphi,
            dl,
            ddl,
            dqh0,
            v0 + dho0 - c[0][0] * e00 - c[0][1] * e01,
            dqh1,
            v1 + dho1 - c[1][0] * e10 - c[1][1] * e11,
            -(pr[0][0] * e00 + pr[0][1] * e01),
            -(pr[1][0] * e10 + pr[1][1] * e11),
        ]

    return f


def solve_ivp_dop853(
    data: LoopData,
    *,
    horizon: float,
    dt: float,
    rtol: float = 1e-12,
    atol: float = 1e-12,
    t_eval: bool = True,
):
    """``scipy.integrate.solve_ivp`` (DOP853) of one scenario (``data`` of batch size 1).

    Returns the state at every step instant ``k dt``, shape (10, N+1, 1) (with ``t_eval``
    False, at the solver's own steps only), and the number of vector-field evaluations.
    """
    from scipy.integrate import solve_ivp

    n = _num_steps(horizon, dt)
    y0 = initial_state(data)[:, 0]
    sol = solve_ivp(
        _scalar_field(data),
        (0.0, n * dt),
        y0,
        method="DOP853",
        t_eval=np.arange(n + 1) * dt if t_eval else None,
        rtol=rtol,
        atol=atol,
    )
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    return sol.y[:, :, None], int(sol.nfev)


def diffrax_available() -> bool:
    try:
        import diffrax  # noqa: F401
    except ImportError:
        return False
    return True


@functools.cache
def _rk4_solver():
    import diffrax

    rk4_tableau = diffrax.ButcherTableau(
        a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
        b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
        b_error=np.zeros(4),
        c=np.array([0.5, 0.5, 1.0]),
    )

    class ClassicalRK4(diffrax.AbstractERK):
        """The classical fourth-order Runge-Kutta method (no error estimate)."""

        tableau = rk4_tableau
        interpolation_cls = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

        def order(self, terms):
            del terms
            return 4

    return ClassicalRK4()


def diffrax_rk4(*, horizon: float, dt: float, record: bool = False):
    """A jitted ``solve(data) -> state``: diffrax RK4 stepping exactly to ``k dt``, vmapped over
    the batch (the last axis of every field of ``data``, given as jax arrays).

    Returns the final state (10, B), or with ``record`` every step's state (10, N+1, B).
    """
    import diffrax
    import jax
    import jax.numpy as jnp

    n = _num_steps(horizon, dt)
    solver = _rk4_solver()
    term = diffrax.ODETerm(lambda t, y, args: field(args, t, y, xp=jnp))

    def one(d: LoopData):
        y0 = initial_state(d, xp=jnp)
        ts = jnp.arange(n + 1, dtype=y0.dtype) * dt
        sol = diffrax.diffeqsolve(
            term,
            solver,
            t0=ts[0],
            t1=ts[-1],
            dt0=None,
            y0=y0,
            args=d,
            stepsize_controller=diffrax.StepTo(ts=ts),
            saveat=diffrax.SaveAt(steps=True) if record else diffrax.SaveAt(t1=True),
            max_steps=n,
        )
        if record:
            return jnp.concatenate([y0[None], sol.ys], axis=0).T  # (10, N+1)
        return sol.ys[-1]

    return jax.jit(jax.vmap(one, in_axes=-1, out_axes=-1))


def agreement(a, b) -> float:
    """Largest difference of two trajectories ``(C, N+1, B)``, per component and scenario
    scaled by that component's largest magnitude along ``b`` (the reference)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        raise ValueError(f"trajectory shapes differ: {a.shape} and {b.shape}")
    scale = np.maximum(np.max(np.abs(b), axis=1, keepdims=True), 1e-300)
    return float(np.max(np.abs(a - b) / scale))


def _num_steps(horizon: float, dt: float) -> int:
    n = round(horizon / dt)
    if n < 1 or abs(n * dt - horizon) > 1e-9 * horizon:
        raise ValueError(f"horizon {horizon} is not a positive whole number of steps dt={dt}")
    return n
