"""Physics checks of the controllers: exact linearisation, disturbance rejection, the DOB
variants, the adaptive projection, the sliding-mode reaching law, and option validation."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SETUPS, fixed_step_solver, jitted_rollout, np_arm_accel, scenario
from scipy.integrate import solve_ivp

from dobjax import controllers as ctl
from dobjax import paper
from dobjax.controllers.dob import lumped_disturbance
from dobjax.controllers.sliding_mode import sliding_surface
from dobjax.plant import arm_dynamics
from dobjax.scenario import ReferenceSample

NOMINAL = paper.NOMINAL_PARAMS
K = np.asarray(paper.K_TRACKING)


def errors(traj):
    """Tracking error e = q - q_d and e', each (N+1, 2)."""
    x, r = np.asarray(traj.x), traj.reference
    return x[:, [0, 2]] - np.asarray(r.q), x[:, [1, 3]] - np.asarray(r.dq)


def linear_error(t, e0, de0, kv, kp):
    """Solution of e'' + kv e' + kp e = 0 (underdamped: kp > kv^2 / 4)."""
    sigma = kv / 2.0
    omega = np.sqrt(kp - sigma**2)
    b = (de0 + sigma * e0) / omega
    return np.exp(-sigma * t) * (e0 * np.cos(omega * t) + b * np.sin(omega * t))


# ----------------------------------------------------------------------------- computed torque


def test_computed_torque_tracks_exactly_on_the_nominal_plant():
    sc = scenario(NOMINAL, sinusoids=False)
    setup = SETUPS["computed_torque"]
    traj = jitted_rollout(setup.controller, 1.0, 1e-3)(setup.gains, sc)
    e, de = errors(traj)
    assert np.max(np.abs(e)) < 1e-8 and np.max(np.abs(de)) < 1e-7, (
        np.abs(e).max(),
        np.abs(de).max(),
    )


def test_computed_torque_error_obeys_the_linear_error_dynamics():
    offset = np.array([0.1, -0.4, 0.05, 0.3])  # [phi, phi', l, l']
    sc = scenario(NOMINAL, sinusoids=False, initial_offset=offset)
    setup = SETUPS["computed_torque"]
    traj = jitted_rollout(setup.controller, 1.0, 1e-3)(setup.gains, sc)
    e, _ = errors(traj)
    t = np.asarray(traj.t)
    for axis, (kv, kp) in enumerate(((K[0], K[1]), (K[2], K[3]))):
        want = linear_error(t, offset[2 * axis], offset[2 * axis + 1], kv, kp)
        assert np.max(np.abs(e[:, axis] - want)) < 1e-8 * abs(offset[2 * axis]) / 0.05


# ----------------------------------------------------------------------------- DOB, constant bias

BIAS = np.array([5.0, 3.0])


@pytest.fixture(scope="module")
def constant_bias_runs():
    sc = scenario(NOMINAL, bias=BIAS, sinusoids=False)
    out = {}
    for name in ("computed_torque", "dob", "dob_uncorrected"):
        setup = SETUPS[name]
        out[name] = jitted_rollout(setup.controller, 3.0, 1e-3)(setup.gains, sc)
    return sc, out


@pytest.mark.expensive
def test_computed_torque_steady_error_is_bias_over_kp(constant_bias_runs):
    _, runs = constant_bias_runs
    traj = runs["computed_torque"]
    e, _ = errors(traj)
    late = np.asarray(traj.t) >= 2.0
    # e'' + kv e' + kp e = -d: steady e = -d / kp (exact: the nominal inverse is exact here).
    np.testing.assert_allclose(
        e[late], np.broadcast_to(-BIAS / K[[1, 3]], e[late].shape), rtol=1e-6
    )


def test_corrected_dob_rejects_a_constant_disturbance(constant_bias_runs):
    _, runs = constant_bias_runs
    t = np.asarray(runs["dob"].t)
    late = t >= 2.0
    e_dob = np.max(np.abs(errors(runs["dob"])[0][late]), axis=0)
    e_ct = np.max(np.abs(errors(runs["computed_torque"])[0][late]), axis=0)
    e_unc = np.max(np.abs(errors(runs["dob_uncorrected"])[0][late]), axis=0)
    assert np.all(e_dob < 1e-6), e_dob
    assert np.all(e_dob < 1e-3 * e_ct), (e_dob, e_ct)
    # Without the correction, d_hat_o converges along the slow mode (eigenvalue ~ -0.0043 of the
    # estimator error system, docs/conventions.md#k_o-root): after 3 s it has barely moved, as
    # in Fig. 6.
    assert np.all(e_unc > 0.9 * e_ct), (e_unc, e_ct)
    # The tracking error decays over time (not just small at one instant).
    e_all = np.abs(errors(runs["dob"])[0])
    assert np.all(np.max(e_all[t >= 2.5], axis=0) < np.max(e_all[(t >= 1.0) & (t < 1.5)], axis=0))


def test_dob_estimate_tracks_the_lumped_disturbance(constant_bias_runs):
    sc, runs = constant_bias_runs
    traj = runs["dob"]
    d = jnp.broadcast_to(jnp.asarray(BIAS), (traj.t.shape[0], 2))
    w = jax.vmap(lambda x, u, dd: lumped_disturbance(NOMINAL, sc.params, x, u, dd))(
        traj.x, traj.u, d
    )
    w = np.asarray(w)
    np.testing.assert_allclose(w, np.broadcast_to(-BIAS, w.shape), rtol=1e-12)  # w = -d here
    late = np.asarray(traj.t) >= 2.0
    d_hat = np.asarray(traj.estimate)
    assert np.max(np.abs(d_hat[late] - w[late])) < 1e-5 * np.max(np.abs(BIAS))
    # The uncorrected estimate lags far behind.
    d_unc = np.asarray(runs["dob_uncorrected"].estimate)
    assert np.all(np.abs(d_unc[-1] - w[-1]) > 0.5 * BIAS)


def test_corrected_dob_rejects_mismatch_and_bias_on_the_true_plant():
    """True plant (input gain 0.35 of nominal), constant reference and bias: w is constant at
    steady state, so the corrected DOB drives the error to zero, computed torque does not."""
    sc = scenario(paper.TRUE_PARAMS, bias=BIAS, sinusoids=False)
    sc = sc._replace(reference=sc.reference._replace(amplitude=jnp.zeros(2)))
    late = {}
    for name in ("computed_torque", "dob"):
        setup = SETUPS[name]
        traj = jitted_rollout(setup.controller, 3.0, 1e-3)(setup.gains, sc)
        e, _ = errors(traj)
        late[name] = np.max(np.abs(e[np.asarray(traj.t) >= 2.5]), axis=0)
    assert np.all(late["computed_torque"] > 0.01), late
    assert np.all(late["dob"] < 1e-4), late


# ----------------------------------------------------------------------------- DOB variants

VARIANTS = (
    "dob",
    "dob_uncorrected",
    "dob_corrected_observer",
    "dob_double_integrator",
    "dob_integrated_K_o",
)


@pytest.mark.expensive
def test_dob_variants_run_and_differ():
    """Over 1 s, the programs of tests/test_regression.py (shared through the session's
    compilation cache)."""
    sc = paper.scenario()
    trajs = {}
    for name in VARIANTS:
        setup = SETUPS[name]
        traj = jitted_rollout(setup.controller, 1.0, 1e-3)(setup.gains, sc)
        assert not bool(traj.diverged), name
        for leaf in (traj.x, traj.u, traj.u_dot, traj.estimate):
            assert np.all(np.isfinite(np.asarray(leaf))), name
        trajs[name] = traj
    for a, b in itertools.combinations(VARIANTS, 2):
        diff = np.max(np.abs(np.asarray(trajs[a].x) - np.asarray(trajs[b].x)))
        assert diff > 1e-4, (a, b, diff)


@pytest.mark.expensive
def test_integrated_K_o_stays_at_the_steady_solution():
    g = paper.dob_gains()
    integrated = SETUPS["dob_integrated_K_o"].controller  # its own gains start at K_o / 2
    y = fixed_step_solver(integrated)(g, paper.scenario(), 1e-3, 1000)
    assert np.max(np.abs(np.asarray(y[1].K_o) - np.asarray(g.K_o))) < 1e-10
    # And the closed loop is then the steady-mode DOB's.
    y_steady = fixed_step_solver(SETUPS["dob"].controller)(g, paper.scenario(), 1e-3, 1000)
    np.testing.assert_allclose(y[0], y_steady[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(y[1].d_hat_o, y_steady[1].d_hat_o, rtol=1e-12, atol=1e-12)


@pytest.mark.expensive
def test_integrated_K_o_converges_from_half():
    g = paper.dob_gains()
    K_star = np.asarray(g.K_o)
    solve = fixed_step_solver(SETUPS["dob_integrated_K_o"].controller)
    g_half = g._replace(K_o=0.5 * g.K_o)
    dist = [np.max(np.abs(K_star - 0.5 * K_star))]
    for n in (1000, 2000, 3000):
        y = solve(g_half, paper.scenario(), 1e-3, n)
        dist.append(np.max(np.abs(np.asarray(y[1].K_o) - K_star)))
    dist = np.array(dist)
    assert np.all(np.diff(dist) < 0), dist
    assert dist[-1] < 0.01 * dist[0], dist

    # Against an independent integration of (A6), K' = -(K A_k + K B K + B^T P), per axis.
    c0, c1 = np.asarray(g.observer[0])
    A_k = np.array([[0.0, 1.0], [-c0, -c1]])
    B = np.array([[0.0], [1.0]])
    P = np.asarray(g.P[0])

    def flow(t, k):
        Kr = k[None, :]
        return -(Kr @ A_k + Kr @ B @ Kr + B.T @ P)[0]

    sol = solve_ivp(flow, (0.0, 1.0), 0.5 * K_star[0], method="DOP853", rtol=1e-12, atol=1e-12)
    y1 = solve(g_half, paper.scenario(), 1e-3, 1000)
    np.testing.assert_allclose(np.asarray(y1[1].K_o[0]), sol.y[:, -1], rtol=1e-9)
    np.testing.assert_allclose(np.asarray(y1[1].K_o[1]), sol.y[:, -1], rtol=1e-9)


def test_dob_rejects_unknown_options():
    with pytest.raises(ValueError, match="observer_input"):
        ctl.dob(NOMINAL, observer_input="both")
    with pytest.raises(ValueError, match="nominal"):
        ctl.dob(NOMINAL, nominal="triple_integrator")
    with pytest.raises(ValueError, match="correction_gain_mode"):
        ctl.dob(NOMINAL, correction_gain_mode="adaptive")


# ----------------------------------------------------------------------------- adaptive


@pytest.mark.expensive
def test_adaptive_input_gain_estimates_respect_the_floor():
    setup = SETUPS["adaptive"]
    floor = 0.1  # the factory's default, used by paper.setups()
    traj = jitted_rollout(setup.controller, 1.0, 5e-5)(setup.gains, paper.scenario())
    assert not bool(traj.diverged)
    theta_m = np.asarray(traj.estimate)[:, :, 2]  # [alpha_m_hat, k_m_hat]
    assert np.all(theta_m >= floor), theta_m.min(axis=0)
    # The projection is exercised: both estimates enter the layer [floor, 2 floor].
    assert np.all(theta_m.min(axis=0) < 2 * floor), theta_m.min(axis=0)
    np.testing.assert_allclose(theta_m[0], [NOMINAL.alpha_m, NOMINAL.k_m])


@pytest.mark.parametrize("floor", [0.0, -0.1, float("nan")])
def test_adaptive_rejects_non_positive_floor(floor):
    with pytest.raises(ValueError, match="input_gain_floor"):
        ctl.adaptive(NOMINAL, input_gain_floor=floor)


# ----------------------------------------------------------------------------- sliding mode

SMC = paper.sliding_mode_gains()
LAM, KAPPA, BND = (np.asarray(v) for v in SMC)


def random_smc_case(rng, inside):
    r = ReferenceSample(
        q=jnp.asarray([rng.uniform(2, 4), rng.uniform(0.8, 1.2)]),
        dq=jnp.asarray(rng.uniform(-3, 3, size=2)),
        ddq=jnp.asarray(rng.uniform(-20, 20, size=2)),
    )
    e = rng.uniform(-0.02, 0.02, size=2)
    width = LAM * BND
    s = rng.uniform(-0.9, 0.9, size=2) * width if inside else rng.choice([-1, 1], 2) * width * 3
    de = s - LAM * e
    q, dq = np.asarray(r.q) + e, np.asarray(r.dq) + de
    x = jnp.asarray([q[0], dq[0], q[1], dq[1]])
    return x, r, s


def nominal_split(x):
    """b_n and f_n of the nominal model at x, from the independent numpy model."""
    f_n = np_arm_accel(NOMINAL, x, [0.0, 0.0], [0.0, 0.0])
    b_n = np.array(
        [
            np_arm_accel(NOMINAL, x, [1.0, 0.0], [0.0, 0.0])[0],
            np_arm_accel(NOMINAL, x, [0.0, 1.0], [0.0, 0.0])[1],
        ]
    )
    return b_n - f_n, f_n


@pytest.mark.parametrize("inside", [True, False])
@pytest.mark.parametrize("seed", range(3))
def test_sliding_mode_law_against_independent_formula(seed, inside):
    """Inside the layer u = b_n^{-1} (q_d'' - lambda e' - kappa S / (lambda b) - f_n), linear in
    S; outside, the S / (lambda b) term saturates at sign(S)."""
    x, r, s = random_smc_case(np.random.RandomState(seed), inside)
    controller = SETUPS["sliding_mode"].controller
    np.testing.assert_allclose(sliding_surface(SMC, x, r), s, rtol=1e-12, atol=1e-14)
    xn = np.asarray(x)
    b_n, f_n = nominal_split(xn)
    de = xn[[1, 3]] - np.asarray(r.dq)
    switch = s / (LAM * BND) if inside else np.sign(s)
    v = np.asarray(r.ddq) - LAM * de - KAPPA * switch
    out = controller.step(SMC, (), 0.0, x, r)
    np.testing.assert_allclose(out.u, (v - f_n) / b_n, rtol=1e-10)
    assert out.state_dot == () and out.estimate == ()


@pytest.mark.parametrize("inside", [True, False])
def test_sliding_surface_obeys_the_reaching_law(inside):
    """With plant = nominal model and d = 0: S' = -kappa sat(S / (lambda b)) exactly."""
    controller = SETUPS["sliding_mode"].controller
    for seed in range(5):
        x, r, s = random_smc_case(np.random.RandomState(10 + seed), inside)
        u = controller.step(SMC, (), 0.0, x, r).u
        xdot = np.asarray(arm_dynamics(NOMINAL, x, u, jnp.zeros(2)))
        s_dot = (xdot[[1, 3]] - np.asarray(r.ddq)) + LAM * (xdot[[0, 2]] - np.asarray(r.dq))
        want = -KAPPA * np.clip(s / (LAM * BND), -1.0, 1.0)
        np.testing.assert_allclose(s_dot, want, rtol=1e-10, atol=1e-10 * np.max(np.abs(KAPPA)))


@pytest.mark.expensive
def test_sliding_surface_along_a_rollout():
    """From outside the layer: S falls linearly at rate kappa, then decays at kappa / (lambda b)."""
    offset = np.array([0.0, 2.0, 0.0, -1.0])  # S(0) = (2, -1): outside both layers
    sc = scenario(NOMINAL, sinusoids=False, initial_offset=offset)
    controller = SETUPS["sliding_mode"].controller
    dt = 1e-4
    traj = jitted_rollout(controller, 0.2, dt)(SMC, sc)
    S = np.asarray(
        jax.vmap(lambda x, q, dq: sliding_surface(SMC, x, ReferenceSample(q, dq, dq)))(
            traj.x, traj.reference.q, traj.reference.dq
        )
    )
    t = np.asarray(traj.t)[:, None]
    S0 = offset[[1, 3]]
    width = LAM * BND
    t1 = (np.abs(S0) - width) / KAPPA  # time the layer is reached
    sign = np.sign(S0)
    want = np.where(
        t <= t1,
        S0 - sign * KAPPA * t,
        sign * width * np.exp(-KAPPA / width * (t - t1)),
    )
    assert np.max(np.abs(S - want)) < 1e-6 * np.max(np.abs(S0)), np.max(np.abs(S - want))
