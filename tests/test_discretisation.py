"""The sampled-data controller's discretisation (``SampledData(..., discretisation=)``,
``simulation.discretisation``): the update matrix against scipy, what each discretisation does
to a pole, the DOB's control invariant under it (Eq. 5), the uncorrected DOB's observer faster
than the period, a gradient through the exact update, and the config key."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from jax.flatten_util import ravel_pytree

from dobjax import ClosedLoop, SampledData, SaveFinal, SaveTrajectory, controllers, paper, simulate
from dobjax.design import coefficients_from_poles
from dobjax.fastmath import unstack
from dobjax.loop import DISCRETISATIONS, parts, update_gain
from dobjax.scenario import initial_state, reference_at
from dobjax.simulation import state_update_gain
from tuning import config
from tuning.config import ConfigError
from tuning.loop import closed_loop

A2 = np.array([[0.0, 1.0], [-300.0 * 400.0, -700.0]])  # poles -300, -400
T = 0.01


def test_euler_is_T_I():
    assert np.array_equal(np.asarray(update_gain("euler", T, A2)), T * np.eye(2))


def test_exact_is_the_integral_of_the_exponential():
    """Gamma = int_0^T exp(A s) ds = A^-1 (exp(A T) - I) for an invertible A (scipy)."""
    want = np.linalg.solve(A2, scipy.linalg.expm(A2 * T) - np.eye(2))
    got = np.asarray(update_gain("exact", T, A2))
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)


def test_exact_with_a_singular_jacobian():
    """An integrator (A with a zero eigenvalue, as the DOB's d_hat_o), where A^-1 does not
    exist: against the series sum_k A^k T^(k+1) / (k+1)!."""
    A = np.array([[0.0, 1.0, 0.0], [-48.0, -14.0, 0.0], [-0.2, -0.7, 0.0]])
    want, term = np.zeros((3, 3)), T * np.eye(3)
    for k in range(1, 40):
        want = want + term
        term = term @ A * T / (k + 1)
    np.testing.assert_allclose(np.asarray(update_gain("exact", T, A)), want, rtol=1e-13, atol=1e-18)


def test_tustin_is_the_bilinear_form():
    want = np.linalg.solve(np.eye(2) - 0.5 * T * A2, T * np.eye(2))
    np.testing.assert_allclose(np.asarray(update_gain("tustin", T, A2)), want, rtol=1e-13)


@pytest.mark.parametrize("disc", ["euler", "exact", "tustin"])
def test_the_pole_per_sample(disc):
    """c' = -p c advanced by c + Gamma f: 1 - pT (euler, unstable beyond pT = 2),
    exp(-pT) (exact), (1 - pT/2) / (1 + pT/2) (tustin)."""
    for pT in (0.1, 1.0, 3.0, 10.0):
        p = pT / T
        g = float(np.asarray(update_gain(disc, T, np.array([[-p]])))[0, 0])
        factor = 1.0 - p * g
        want = {"euler": 1 - pT, "exact": np.exp(-pT), "tustin": (1 - pT / 2) / (1 + pT / 2)}
        assert g == pytest.approx((1.0 - want[disc]) / p, rel=1e-12)
        assert factor == pytest.approx(want[disc], rel=1e-9, abs=1e-11)
        assert abs(factor) < 1.0 or (disc == "euler" and pT >= 2.0)


def test_exact_solves_an_affine_state_under_the_hold():
    """c' = A c + b with b held: c + Gamma (A c + b) is exp(A T) c + int exp(A s) ds b."""
    c, b = np.array([0.3, -2.0]), np.array([5.0, 7.0])
    gamma = np.asarray(update_gain("exact", T, A2))
    want = (
        scipy.linalg.expm(A2 * T) @ c
        + np.linalg.solve(A2, scipy.linalg.expm(A2 * T) - np.eye(2)) @ b
    )
    np.testing.assert_allclose(c + gamma @ (A2 @ c + b), want, rtol=1e-11)


def _dob_setup(correction: bool, poles=(-300.0, -400.0)):
    obs = jnp.stack([jnp.asarray(coefficients_from_poles(*poles))] * 2)
    gains = controllers.make_dob_gains(
        paper.K_TRACKING, obs, paper.DOB_Q_SCALE * jnp.stack([jnp.eye(2)] * 2)
    )
    return controllers.dob(paper.NOMINAL_PARAMS, correction=correction), gains


def _run(ctl, gains, disc, horizon, period=T):
    loop = ClosedLoop(ctl, parts=(SampledData(period, 0, disc),))
    record = {"traj": SaveTrajectory(), "end": SaveFinal()}
    run = jax.jit(lambda g: simulate(loop, g, paper.scenario(), horizon=horizon, dt=1e-3,
                                     record=record))  # fmt: skip
    return run(gains)


@pytest.mark.expensive
def test_the_dobs_control_does_not_depend_on_the_discretisation():
    """With K_o of Eq. (5), d_hat = d_hat_o - K_o e is a left null vector of the controller's
    A (its rate under the held measurement is -K_o0 q' - K_o1 v, no state in it), so every
    Gamma = T I + (a series in A) moves it by the same T w^T f: the command, and so the loop,
    is the same under euler, exact and tustin, while the observer states differ."""
    ctl, gains = controllers.dob(paper.NOMINAL_PARAMS), paper.dob_gains()
    sc = paper.scenario()
    x0, r0 = initial_state(sc), reference_at(sc.reference, 0.0)
    c0 = ctl.init(gains, 0.0, x0, r0)
    flat, unravel = ravel_pytree(c0)
    A = jax.jacfwd(
        lambda f: ravel_pytree(ctl.step(gains, unravel(f), 0.0, unstack(x0), r0).state_dot)[0]
    )(flat)
    K_o = np.asarray(gains.K_o)
    for i in range(2):  # d_hat_i = d_hat_o_i - K_o[i] . x_hat[i] + (terms of the measurement)
        w = np.zeros(6)
        w[2 * i : 2 * i + 2] = -K_o[i]
        w[4 + i] = 1.0
        np.testing.assert_allclose(w @ np.asarray(A), 0.0, atol=1e-9)
    runs = {d: _run(ctl, gains, d, 0.5) for d in DISCRETISATIONS}
    for d in ("exact", "tustin"):
        np.testing.assert_allclose(
            runs[d]["traj"].u, runs["euler"]["traj"].u, rtol=1e-11, atol=1e-9
        )
        np.testing.assert_allclose(
            runs[d]["traj"].x, runs["euler"]["traj"].x, rtol=1e-12, atol=1e-12
        )
        x_hat_d = np.asarray(runs[d]["end"].controller_state.x_hat)
        x_hat_e = np.asarray(runs["euler"]["end"].controller_state.x_hat)
        assert np.max(np.abs(x_hat_d - x_hat_e)) > 1e-4  # the observer states do differ


@pytest.mark.expensive
def test_an_observer_faster_than_the_period_needs_exact():
    """The DOB without the correction (d_hat = d_hat_o): the observer poles -300, -400 are the
    controller's own, |p| T = 3 and 4 at T = 10 ms. Forward Euler's 1 - pT is beyond -1 and
    the loop diverges; the exact and the Tustin updates are stable and track."""
    ctl, gains = _dob_setup(False)
    runs = {d: _run(ctl, gains, d, 1.0) for d in DISCRETISATIONS}
    assert bool(runs["euler"]["traj"].diverged)
    for d in ("exact", "tustin"):
        tr = runs[d]["traj"]
        assert not bool(tr.diverged)
        err = np.sqrt(np.mean((np.asarray(tr.x[:, 0::2]) - np.asarray(tr.reference.q)) ** 2, 0))
        assert np.all(err < 0.5)


@pytest.mark.expensive
def test_the_gradient_through_the_exact_update():
    """d/d(observer) of a sampled rollout's end state through Gamma (a matrix exponential of
    the Jacobian): reverse mode against central differences, float64."""
    ctl, gains = _dob_setup(False, (-30.0, -40.0))

    def f(c1):
        g = gains._replace(observer=gains.observer.at[0, 1].set(c1))
        loop = ClosedLoop(ctl, parts=(SampledData(T, 0, "exact"),))
        end = simulate(loop, g, paper.scenario(), horizon=0.1, dt=1e-3, record=SaveFinal())
        return jnp.sum(end.controller_state.d_hat_o) + jnp.sum(end.x)

    c1 = gains.observer[0, 1]
    ad = float(jax.grad(f)(c1))
    h = 1e-4 * float(c1)
    fd = (float(f(c1 + h)) - float(f(c1 - h))) / (2 * h)
    assert ad == pytest.approx(fd, rel=1e-6)
    assert abs(ad) > 0.0


def test_state_update_gain_is_none_for_euler_and_stateless():
    ctl, gains = _dob_setup(True)
    sc = paper.scenario()
    x0, r0 = initial_state(sc), reference_at(sc.reference, 0.0)
    c0 = ctl.init(gains, 0.0, x0, r0)
    assert state_update_gain(ctl, gains, "euler", T, c0, unstack(x0), r0) is None
    ct = controllers.computed_torque(paper.NOMINAL_PARAMS)
    assert (
        state_update_gain(ct, paper.computed_torque_gains(), "exact", T, (), unstack(x0), r0)
        is None
    )


def test_the_keyword_form_and_its_checks():
    assert parts(control_period=T, discretisation="exact") == (SampledData(T, 0, "exact"),)
    assert parts(control_period=T) == (SampledData(T, 0, "euler"),)
    with pytest.raises(ValueError, match="discretisation must be one of"):
        parts(control_period=T, discretisation="rk4")
    with pytest.raises(ValueError, match="needs a control_period"):
        parts(discretisation="exact")
    with pytest.raises(ValueError, match="discretisation must be one of"):
        simulate(ClosedLoop(controllers.computed_torque(paper.NOMINAL_PARAMS),
                            parts=(SampledData(T, 0, "zoh"),)),
                 paper.computed_torque_gains(), paper.scenario(), horizon=0.02)  # fmt: skip


def test_the_config_key():
    cfg = config.load()
    assert cfg.simulation.discretisation == "euler"
    assert cfg.to_dict()["simulation"]["discretisation"] == "euler"
    over = {"simulation": {"control_period": 0.005, "discretisation": "exact"},
            "constraints": {"max_pole": 100.0}}  # fmt: skip
    cfg = config.load(None, over)
    (sampled,) = closed_loop(cfg).parts
    assert sampled == SampledData(0.005, 0, "exact")
    assert config.load(None, cfg.to_dict()) == cfg
    for bad in ("zoh", 1, None, ["exact"]):
        with pytest.raises(ConfigError, match=r"simulation\.discretisation") as e:
            config.load(None, {"simulation": {"discretisation": bad}})
        assert "\n" not in str(e.value)
