"""Gradients of a tracking cost through a short DOB rollout and the gain design (P, K_o).

The cost is the sum over axes of rms_error^2 of a 0.3 s rollout on the paper's scenario; it is
differentiated with respect to the designer's choices (k1..k4, Q per axis, observer [c0, c1] per
axis) through ``make_dob_gains`` (Lyapunov solve and Eq. (5), both implicitly differentiated),
the RK4 scan and the metrics. Reference: float64 central finite differences.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SETUPS

from dobjax import compute_metrics, paper, rollout
from dobjax.controllers import make_dob_gains

pytestmark = pytest.mark.expensive

HORIZON, DT = 0.3, 1e-3
CONTROLLER = SETUPS["dob"].controller
K0, OBS0, Q0 = (np.asarray(v) for v in paper.dob_design())


def cost(k, observer, Q, sc):
    gains = make_dob_gains(k, observer, Q)
    traj = rollout(CONTROLLER, gains, sc, horizon=HORIZON, dt=DT)
    return jnp.sum(compute_metrics(traj).rms_error ** 2)


cost_jit = jax.jit(cost)
value_and_grad_jit = jax.jit(jax.value_and_grad(cost, argnums=(0, 1, 2)))


@pytest.fixture(scope="module")
def grads():
    sc = paper.scenario()
    value, g = value_and_grad_jit(K0, OBS0, Q0, sc)
    np.testing.assert_allclose(value, cost_jit(K0, OBS0, Q0, sc), rtol=1e-14)
    # The gains derived from the designer's choices are the paper's.
    np.testing.assert_allclose(make_dob_gains(K0, OBS0, Q0).K_o, paper.dob_gains().K_o, rtol=1e-14)
    return sc, [np.asarray(v) for v in g]


def central_difference(fn, x0, direction, rel_step=1e-6):
    h = rel_step * max(float(np.max(np.abs(x0[direction != 0]))), 1.0)
    return (float(fn(x0 + h * direction)) - float(fn(x0 - h * direction))) / (2.0 * h)


def check(fd, ad, what):
    rel = abs(fd - ad) / max(abs(fd), 1e-300)
    print(f"{what}: fd {fd:.10e} ad {ad:.10e} rel {rel:.2e}")
    assert rel < 1e-5, (what, fd, ad, rel)


@pytest.mark.parametrize("i", range(4))
def test_grad_wrt_tracking_gains(grads, i):
    sc, (g_k, _, _) = grads
    e = np.zeros(4)
    e[i] = 1.0
    fd = central_difference(lambda k: cost_jit(k, OBS0, Q0, sc), K0, e)
    check(fd, float(g_k[i]), f"k{i + 1}")


@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize("entry", [(0, 0), (1, 1)])
def test_grad_wrt_Q_diagonal(grads, axis, entry):
    """dJ/dQ_00 is ~1e-7, a thousand times smaller than dJ/dk: at a 1e-6 relative step the
    rollout's round-off (~1e-15 in J) costs 1e-4 relative error, so this uses a 1e-4 step
    (truncation error ~1e-7 relative there; checked down to 2e-8 at 1e-3)."""
    sc, (_, _, g_Q) = grads
    d = np.zeros_like(Q0)
    d[(axis, *entry)] = 1.0
    fd = central_difference(lambda Q: cost_jit(K0, OBS0, Q, sc), Q0, d, rel_step=1e-4)
    check(fd, float(np.sum(g_Q * d)), f"Q[{axis}]{entry}")


@pytest.mark.parametrize("axis", [0, 1])
def test_cost_does_not_depend_on_Q_off_diagonal(grads, axis):
    """For A_k = [[0, 1], [-c0, -c1]], the symmetric off-diagonal direction of Q changes P only
    in P_00 (A_k^T dP + dP A_k = -[[0, 1], [1, 0]] gives dP = [[-1, 0], [0, 0]]), and neither the
    estimation law (B^T P) nor Eq. (5) sees P_00: the derivative is zero, exactly."""
    sc, (g_k, _, g_Q) = grads
    d = np.zeros_like(Q0)
    d[axis, 0, 1] = d[axis, 1, 0] = 1.0
    fd = central_difference(lambda Q: cost_jit(K0, OBS0, Q, sc), Q0, d, rel_step=1e-4)
    ad = float(np.sum(g_Q * d))
    scale = float(np.max(np.abs(g_k)))
    assert abs(ad) < 1e-14 * scale and abs(fd) < 1e-10 * scale, (fd, ad)
    _, dg = jax.jvp(lambda Q: make_dob_gains(K0, OBS0, Q), (jnp.asarray(Q0),), (jnp.asarray(d),))
    np.testing.assert_allclose(dg.P[axis], [[-1.0, 0.0], [0.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(dg.K_o, 0.0, atol=1e-12)


@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize("coef", [0, 1])
def test_grad_wrt_observer_coefficients(grads, axis, coef):
    sc, (_, g_obs, _) = grads
    d = np.zeros_like(OBS0)
    d[axis, coef] = 1.0
    fd = central_difference(lambda o: cost_jit(K0, o, Q0, sc), OBS0, d)
    check(fd, float(g_obs[axis, coef]), f"observer[{axis}, c{coef}]")


def test_gradients_are_nonzero_where_they_should_be(grads):
    _, (g_k, g_obs, g_Q) = grads
    assert np.all(np.abs(g_k) > 0) and np.all(np.abs(g_obs) > 0)
    assert np.all(np.abs(g_Q[:, [0, 1], [0, 1]]) > 0)


def test_vmap_of_grad_over_scenarios_equals_loop(grads):
    sc0, ref0 = grads
    sc1 = sc0._replace(
        disturbance=sc0.disturbance._replace(phase=jnp.array([[0.5, 1.0], [-1.0, 0.3]])),
        initial_offset=jnp.array([0.05, 0.0, -0.02, 0.1]),
    )
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), sc0, sc1)
    batched = jax.jit(jax.vmap(jax.grad(cost, argnums=(0, 1, 2)), in_axes=(None, None, None, 0)))(
        K0, OBS0, Q0, both
    )
    ref1 = [np.asarray(g) for g in value_and_grad_jit(K0, OBS0, Q0, sc1)[1]]
    for i, ref in enumerate((ref0, ref1)):
        for a, b in zip(batched, ref, strict=True):
            np.testing.assert_allclose(a[i], b, rtol=1e-11, atol=1e-15)
    assert not np.allclose(ref0[0], ref1[0])


def test_every_summary_metric_has_a_finite_gradient_matching_differences():
    """Each running metric of rollout_summary, differentiated on its own with respect to k1..k4.

    The maxima and total variations go through the cubic's turning points; their square root
    once had an infinite derivative wherever there is no turning point, which made these
    gradients NaN (0 * inf) although the metrics themselves were right.
    """
    from dobjax.simulation import Summary, rollout_summary

    fields = [f for f in Summary._fields if f not in ("horizon", "settle_span", "diverged",
                                                      "diverged_at")]  # fmt: skip
    sc, gains = paper.scenario(), SETUPS["dob"].gains

    def metrics(k):
        s = rollout_summary(CONTROLLER, gains._replace(k=k), sc, horizon=HORIZON, dt=DT)
        return jnp.stack([jnp.sum(getattr(s, f)) for f in fields])

    k0 = jnp.asarray(gains.k)
    jac = np.asarray(jax.jit(jax.jacrev(metrics))(k0))
    assert np.all(np.isfinite(jac)), dict(zip(fields, jac, strict=True))
    m = jax.jit(metrics)
    for i in range(4):
        h = 1e-6 * max(1.0, abs(float(k0[i])))
        e = jnp.zeros(4).at[i].set(h)
        fd = (np.asarray(m(k0 + e)) - np.asarray(m(k0 - e))) / (2 * h)
        for f, a, b in zip(fields, jac[:, i], fd, strict=True):
            assert abs(a - b) <= 1e-5 * max(abs(b), 1e-8), (f, i, a, b)
