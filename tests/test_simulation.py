"""Tests of dobjax.simulation: the scan rollout, batching, an independent ODE solver, divergence,
step convergence of the defaults and input validation."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SETUPS, fixed_step_solver, jitted_rollout, rel_err, run, scenario
from jax.flatten_util import ravel_pytree
from scipy.integrate import solve_ivp

from dobjax import compute_metrics, paper, rollout
from dobjax.integrate import rk4
from dobjax.metrics import from_summary, summarize
from dobjax.plants import arm
from dobjax.scenario import initial_state, reference_at
from dobjax.simulation import Summary, closed_loop, num_steps, rollout_final, rollout_summary


def batch(scenarios):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *scenarios)


def three_scenarios():
    base = paper.scenario()
    p2 = base.params._replace(alpha_m=jnp.asarray(0.5), k_s=jnp.asarray(1.1))
    return [
        base,
        base._replace(
            params=p2,
            disturbance=base.disturbance._replace(phase=jnp.array([[0.3, 1.0], [-0.5, 2.0]])),
        ),
        base._replace(
            disturbance=base.disturbance._replace(phase=jnp.array([[1.5, 0.0], [0.0, -1.0]])),
            initial_offset=jnp.array([0.1, -0.5, 0.05, 0.2]),
        ),
    ]


# ----------------------------------------------------------------------------- scan vs loop


@pytest.mark.expensive
@pytest.mark.parametrize("name", ["dob", "adaptive"])
def test_rollout_equals_python_loop_of_rk4_steps(name):
    setup = SETUPS[name]
    sc = three_scenarios()[2]  # with an initial offset
    horizon, dt = 0.2, 1e-3
    traj = run(name, sc, horizon, dt)

    f = closed_loop(setup.controller, setup.gains, sc)
    step = jax.jit(lambda t, y: rk4(f, t, y, dt))
    x0 = initial_state(sc)
    y = (x0, setup.controller.init(setup.gains, 0.0, x0, reference_at(sc.reference, 0.0)))
    xs, us, ests = [], [], []
    n = round(horizon / dt)
    for k in range(n):
        xs.append(y[0])
        y, aux = step(jnp.asarray(k * dt), y)
        us.append(aux.u)
        ests.append(aux.estimate)
    xs.append(y[0])
    _, aux = jax.jit(f)(jnp.asarray(n * dt), y)
    us.append(aux.u)
    ests.append(aux.estimate)

    assert traj.x.shape == (n + 1, 4) and traj.t.shape == (n + 1,)
    np.testing.assert_allclose(traj.t, np.arange(n + 1) * dt, rtol=1e-15, atol=0)
    assert rel_err(traj.x, np.stack(xs)) < 1e-12
    assert rel_err(traj.u, np.stack(us)) < 1e-12
    assert rel_err(traj.estimate, np.stack(ests)) < 1e-12
    r = jax.vmap(lambda t: reference_at(sc.reference, t))(traj.t)
    np.testing.assert_allclose(traj.reference.q, r.q, rtol=1e-14)
    np.testing.assert_allclose(traj.reference.ddq, r.ddq, rtol=1e-12, atol=1e-12)
    assert not bool(traj.diverged) and np.isinf(float(traj.diverged_at))


def test_u_dot_is_the_time_derivative_of_u():
    """u_dot (one jvp along the flow) against a 4th-order finite difference of the samples."""
    sc = paper.scenario()
    dt = 1e-4
    traj = run("dob", sc, 0.05, dt)
    u, u_dot = np.asarray(traj.u), np.asarray(traj.u_dot)
    fd = (u[:-4] - 8 * u[1:-3] + 8 * u[3:-1] - u[4:]) / (12 * dt)
    assert rel_err(fd, u_dot[2:-2]) < 1e-6


@pytest.mark.expensive
def test_vmap_over_scenarios_equals_loop():
    scs = three_scenarios()
    horizon, dt = 0.2, 1e-3
    setup = SETUPS["dob"]
    one = jitted_rollout("dob", horizon, dt)
    many = jax.jit(
        jax.vmap(lambda sc: rollout(setup.controller, setup.gains, sc, horizon=horizon, dt=dt))
    )(batch(scs))
    for i, sc in enumerate(scs):
        single = one(setup.gains, sc)
        for a, b in zip(jax.tree.leaves(many), jax.tree.leaves(single), strict=True):
            np.testing.assert_allclose(a[i], b, rtol=1e-13, atol=1e-13)
    # The scenarios do differ.
    assert rel_err(many.x[0], many.x[1]) > 1e-3 and rel_err(many.x[0], many.x[2]) > 1e-3


# ----------------------------------------------------------------------------- solve_ivp


@pytest.mark.expensive
def test_dob_agrees_with_solve_ivp_dop853():
    setup = SETUPS["dob"]
    sc = paper.scenario()
    horizon, dt = 0.5, 1e-3
    traj = run("dob", sc, horizon, dt)

    f = closed_loop(setup.controller, setup.gains, sc)
    x0 = initial_state(sc)
    y0 = (x0, setup.controller.init(setup.gains, 0.0, x0, reference_at(sc.reference, 0.0)))
    flat0, unravel = ravel_pytree(y0)
    flat_f = jax.jit(lambda t, y: ravel_pytree(f(t, unravel(y))[0])[0])
    sol = solve_ivp(
        lambda t, y: np.asarray(flat_f(t, y)),
        (0.0, horizon),
        np.asarray(flat0),
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
        t_eval=np.asarray(traj.t),
    )
    assert sol.success
    x_ref = np.stack([np.asarray(unravel(y)[0]) for y in sol.y.T])
    err = np.max(np.abs(np.asarray(traj.x) - x_ref), axis=0)
    scale = np.max(np.abs(x_ref), axis=0)
    print("solve_ivp max abs err per state", err, "relative", err / scale)
    assert np.all(err < 1e-8 * np.maximum(scale, 1.0))
    # The controller state (observer, d_hat_o) at the end, from the same RK4 steps.
    y_end = fixed_step_solver(setup.controller, "rk4")(setup.gains, sc, dt, round(horizon / dt))
    assert rel_err(ravel_pytree(y_end)[0], sol.y[:, -1]) < 1e-8


# ----------------------------------------------------------------------------- divergence


def _bad_scenario():
    """Computed torque on the nominal plant with d2 = 1000: steady l error -2.5 m, l hits 0."""
    return scenario(paper.NOMINAL_PARAMS, bias=(0.0, 1000.0), sinusoids=False)


@pytest.mark.expensive
def test_divergence_is_flagged_and_frozen():
    traj = run("computed_torque", _bad_scenario(), 1.0, 1e-3)
    assert bool(traj.diverged)
    t_div = float(traj.diverged_at)
    assert 0.0 < t_div < 1.0
    for leaf in (traj.x, traj.u, traj.u_dot, traj.reference.q):
        assert np.all(np.isfinite(np.asarray(leaf))), leaf
    # Frozen at the last valid state: l > min_length there, constant from then on.
    k = round(t_div / 1e-3)
    x = np.asarray(traj.x)
    assert np.all(x[k - 1 :] == x[k - 1])
    assert x[k - 1, 2] > 1e-3
    assert np.all(x[: k - 1, 2] > x[k - 1, 2])  # l decreased monotonically on the way down
    m = compute_metrics(traj)
    assert bool(m.diverged)


@pytest.mark.expensive
def test_no_divergence_flag_on_paper_scenario():
    traj = run("computed_torque", paper.scenario(), 1.0, 1e-3)
    assert not bool(traj.diverged)
    assert float(traj.diverged_at) == np.inf


@pytest.mark.expensive
def test_only_the_bad_scenario_is_flagged_in_a_batch():
    good = scenario(paper.NOMINAL_PARAMS, bias=(0.0, 5.0), sinusoids=False)
    scs = [
        good,
        _bad_scenario(),
        paper.scenario(paper.NOMINAL_PARAMS)._replace(disturbance=good.disturbance),
    ]
    setup = SETUPS["computed_torque"]
    trajs = jax.jit(
        jax.vmap(lambda sc: rollout(setup.controller, setup.gains, sc, horizon=1.0, dt=1e-3))
    )(batch(scs))
    np.testing.assert_array_equal(trajs.diverged, [False, True, False])
    assert np.isinf(trajs.diverged_at[0]) and np.isinf(trajs.diverged_at[2])
    assert np.isfinite(trajs.diverged_at[1])
    assert np.all(np.isfinite(trajs.x))
    single = run("computed_torque", _bad_scenario(), 1.0, 1e-3)
    np.testing.assert_allclose(trajs.x[1], single.x, rtol=1e-13, atol=1e-13)
    assert float(trajs.diverged_at[1]) == float(single.diverged_at)


@pytest.mark.expensive
@pytest.mark.parametrize("name", ["dob", "adaptive"])
def test_rollout_final_is_the_trajectory_end(name):
    """The end state alone is the trajectory's last sample, under vmap, with its flags."""
    setup = SETUPS[name]
    scs = batch(three_scenarios())

    def both(sc):
        kw = dict(horizon=0.2, dt=setup.dt)
        return (
            rollout(setup.controller, setup.gains, sc, **kw),
            rollout_final(setup.controller, setup.gains, sc, **kw),
        )

    traj, final = jax.jit(jax.vmap(both))(scs)
    np.testing.assert_allclose(final.x, traj.x[:, -1], rtol=1e-13, atol=1e-15)
    sc0 = paper.scenario()
    c0 = setup.controller.init(
        setup.gains, 0.0, initial_state(sc0), reference_at(sc0.reference, 0.0)
    )
    assert jax.tree.structure(final.controller_state) == jax.tree.structure(c0)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(final.controller_state))
    np.testing.assert_array_equal(final.diverged, traj.diverged)
    np.testing.assert_array_equal(final.diverged_at, traj.diverged_at)


def test_rollout_final_flags_divergence():
    setup = SETUPS["computed_torque"]
    kw = dict(horizon=1.0, dt=1e-3)
    traj = run("computed_torque", _bad_scenario(), 1.0, 1e-3)
    final = jax.jit(lambda sc: rollout_final(setup.controller, setup.gains, sc, **kw))(
        _bad_scenario()
    )
    assert bool(final.diverged) and float(final.diverged_at) == float(traj.diverged_at)
    np.testing.assert_array_equal(final.x, traj.x[-1])  # frozen at the last valid state


@pytest.mark.expensive
def test_length_limits_trigger_at_the_first_crossing():
    """The arm's min_length and max_length (dobjax.plants.arm.plant) flag at the first step
    whose state crosses them."""
    sc = scenario(paper.NOMINAL_PARAMS, sinusoids=False)  # l tracks 1 + 0.2 sin(2 pi t)
    dt = 1e-3
    free = run("computed_torque", sc, 1.0, dt)
    l = np.asarray(free.x[:, 2])
    assert not bool(free.diverged)
    for kw, crossed in (
        ({"max_length": 1.1}, l > 1.1),
        ({"min_length": 0.9}, l <= 0.9),
    ):
        traj = run("computed_torque", sc, 1.0, dt, plant=arm.plant(**kw))
        k = int(np.argmax(crossed))  # first sample past the limit
        assert bool(traj.diverged), kw
        assert float(traj.diverged_at) == pytest.approx(k * dt, abs=1e-12), kw
        x = np.asarray(traj.x)
        np.testing.assert_array_equal(x[:k], free.x[:k])
        assert np.all(x[k:] == x[k - 1])


@pytest.mark.expensive
def test_nonfinite_state_is_flagged():
    """A velocity offset that throws l through zero within the first steps: NaN never escapes."""
    sc = scenario(paper.NOMINAL_PARAMS, sinusoids=False, initial_offset=(0.0, 0.0, 0.0, -500.0))
    traj = run("dob", sc, 0.2, 1e-3)
    assert bool(traj.diverged) and np.isfinite(float(traj.diverged_at))
    assert np.all(np.isfinite(np.asarray(traj.x)))
    assert np.all(np.isfinite(np.asarray(traj.u)))


# ----------------------------------------------------------------------------- step convergence


@pytest.mark.expensive
@pytest.mark.parametrize("name", ["computed_torque", "dob", "dob_uncorrected"])
def test_default_step_is_converged(name):
    sc = paper.scenario()
    setup = SETUPS[name]

    def metrics(dt):
        f = jax.jit(
            lambda g, s: compute_metrics(rollout(setup.controller, g, s, horizon=5.0, dt=dt))
        )
        return f(setup.gains, sc)

    coarse, fine = metrics(paper.DT), metrics(paper.DT / 4)
    assert not bool(coarse.diverged) and not bool(fine.diverged)
    worst = 0.0
    for field in coarse._fields:
        if field == "diverged" or getattr(coarse, field) is None:  # None: actuator, not asked
            continue
        a, b = np.asarray(getattr(coarse, field)), np.asarray(getattr(fine, field))
        # A signed mean error sits near zero: its natural scale is the RMS error it belongs to.
        scale = np.asarray(fine.rms_error_after_1s) if field.startswith("mean_") else np.abs(b)
        rel = np.max(np.abs(a - b) / scale)
        worst = max(worst, rel)
        assert rel < 1e-6, (field, a, b)
    print(name, "worst relative metric change dt=1e-3 vs 2.5e-4:", worst)


# ----------------------------------------------------------------------------- validation


def test_bad_inputs_raise():
    setup = SETUPS["dob"]
    sc = paper.scenario()
    with pytest.raises(ValueError, match="whole number"):
        rollout(setup.controller, setup.gains, sc, horizon=1.0, dt=0.3)
    with pytest.raises(ValueError, match="positive"):
        rollout(setup.controller, setup.gains, sc, horizon=1.0, dt=-1e-3)
    with pytest.raises(ValueError, match="positive"):
        rollout(setup.controller, setup.gains, sc, horizon=0.0, dt=1e-3)
    with pytest.raises(ValueError, match="integrator"):
        rollout(setup.controller, setup.gains, sc, horizon=0.1, dt=1e-3, integrator="rk45")
    assert num_steps(5.0, 1e-3) == 5000
    assert num_steps(0.3, 0.1) == 3  # 0.3 / 0.1 is 2.9999999999999996 in floating point


@pytest.mark.parametrize("l_offset", [-0.9995, -2.0])
def test_invalid_initial_state_has_diverged_at_zero(l_offset):
    """l(0) = 5e-4 (below min_length, then pushed back up) and l(0) = -1 are flagged at t = 0."""
    sc = scenario(paper.NOMINAL_PARAMS, sinusoids=False, initial_offset=(0.0, 0.0, l_offset, 0.0))
    traj = run("dob", sc, 0.2, 1e-3)
    assert bool(traj.diverged)
    assert float(traj.diverged_at) == 0.0
    x = np.asarray(traj.x)
    assert np.all(x == x[0])


# ----------------------------------------------------------------------------- online summary


def _summary_fn(name, horizon, dt, **kw):
    """``jit(rollout_summary)`` of the setup ``name`` as a function of ``(gains, scenario)``."""
    return _summary_jit(name, horizon, dt, tuple(sorted(kw.items())))


@functools.cache
def _summary_jit(name, horizon, dt, kw):
    controller = SETUPS[name].controller
    return jax.jit(
        lambda g, sc: rollout_summary(controller, g, sc, horizon=horizon, dt=dt, **dict(kw))
    )


SETTLE = 0.5  # inside the 1 s horizon, so that the "after transients" integrals are exercised


def _assert_summaries_close(online, offline, rtol=1e-12):
    for field in Summary._fields:
        a, b = np.asarray(getattr(online, field)), np.asarray(getattr(offline, field))
        if field in ("diverged", "diverged_at"):
            np.testing.assert_array_equal(a, b, err_msg=field)
            continue
        scale = max(float(np.max(np.abs(b))), 1e-300)
        assert float(np.max(np.abs(a - b))) <= rtol * scale, (field, a, b)


@pytest.mark.expensive
@pytest.mark.parametrize("name", ["dob", "sliding_mode"])
def test_summary_metrics_equal_trajectory_metrics(name):
    """from_summary(rollout_summary(...)) == compute_metrics(rollout(...)), to 1e-12 relative."""
    sc = paper.scenario()
    horizon, dt = 1.0, 1e-3
    traj = run(name, sc, horizon, dt)
    online = _summary_fn(name, horizon, dt, settle_time=SETTLE)(SETUPS[name].gains, sc)
    assert not bool(traj.diverged) and not bool(online.diverged)
    _assert_summaries_close(online, summarize(traj, settle_time=SETTLE))
    m_online = from_summary(online)
    m_traj = compute_metrics(traj, settle_time=SETTLE)
    for field in m_traj._fields:
        if getattr(m_traj, field) is None:  # the actuator's metrics, not asked for: both None
            assert getattr(m_online, field) is None, field
            continue
        a, b = np.asarray(getattr(m_online, field)), np.asarray(getattr(m_traj, field))
        if field == "diverged":
            np.testing.assert_array_equal(a, b)
            continue
        assert np.all(np.isfinite(b)), field
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=0, err_msg=field)
    assert float(online.horizon) == pytest.approx(horizon, rel=1e-15)
    assert float(online.settle_span) == pytest.approx(horizon - SETTLE, rel=1e-12)


@pytest.mark.expensive
@pytest.mark.parametrize(
    ("offset", "at_zero"),
    [((0.0, 0.0, 0.0, -500.0), False), ((0.0, 0.0, -2.0, 0.0), True)],
)
def test_summary_and_trajectory_agree_on_divergence(offset, at_zero):
    """The divergence flag and time are the same from both entry points, and so is everything
    accumulated over the frozen state."""
    sc = paper.scenario()._replace(initial_offset=jnp.asarray(offset))
    horizon, dt = 1.0, 1e-3
    traj = run("dob", sc, horizon, dt)
    online = _summary_fn("dob", horizon, dt, settle_time=SETTLE)(SETUPS["dob"].gains, sc)
    assert bool(traj.diverged) and bool(online.diverged)
    assert float(online.diverged_at) == float(traj.diverged_at)
    assert (float(online.diverged_at) == 0.0) == at_zero
    _assert_summaries_close(online, summarize(traj, settle_time=SETTLE))
    assert bool(from_summary(online).diverged) and bool(compute_metrics(traj).diverged)


@pytest.mark.slow  # four gradient programs compiled (20 s): in .ci/run's -m slow step
@pytest.mark.expensive
def test_summary_checkpoint_gives_the_same_value_and_gradient():
    setup = SETUPS["dob"]
    sc = paper.scenario()
    k0 = jnp.asarray(setup.gains.k)

    def cost(k, checkpoint):
        s = rollout_summary(
            setup.controller, setup.gains._replace(k=k), sc, horizon=0.3, dt=1e-3,
            checkpoint=checkpoint,
        )  # fmt: skip
        return jnp.sum(from_summary(s).rms_error ** 2)

    policies = (False, True, "steps", "blocks")
    results = {c: jax.jit(jax.value_and_grad(lambda k, c=c: cost(k, c)))(k0) for c in policies}
    v0, g0 = results[False]
    assert np.all(np.asarray(g0) != 0)
    for c in policies[1:]:
        v1, g1 = results[c]
        assert float(v1) == pytest.approx(float(v0), rel=1e-14), c
        np.testing.assert_allclose(g1, g0, rtol=1e-12, atol=0, err_msg=str(c))


def test_an_unknown_checkpoint_policy_is_refused():
    setup = SETUPS["dob"]
    with pytest.raises(ValueError, match="checkpoint must be one of"):
        rollout_summary(setup.controller, setup.gains, paper.scenario(), horizon=0.01,
                        checkpoint="every")  # fmt: skip


@pytest.mark.expensive
def test_checkpoint_segments_cover_any_step_count():
    """sqrt(n) segments or blocks plus a remainder: 0.307 s is 307 steps = 17 x 18 + 1 = 30 x
    10 + 7 (307 is prime)."""
    setup = SETUPS["dob"]
    sc = paper.scenario()
    a, b, c = (
        rollout_summary(setup.controller, setup.gains, sc, horizon=0.307, checkpoint=c)
        for c in (False, True, "blocks")
    )
    for key, v in a._asdict().items():
        np.testing.assert_allclose(getattr(b, key), v, rtol=1e-14, atol=0, err_msg=key)
        np.testing.assert_allclose(getattr(c, key), v, rtol=1e-14, atol=0, err_msg=key)


def test_segment_and_block_lengths_divide_the_steps_where_they_can():
    from dobjax.simulation import BLOCK_STEPS, _divisor_near, _segment_length

    assert [_segment_length(n) for n in (1, 307, 1000, 5000)] == [1, 17, 25, 50]
    blocks = [_divisor_near(n, BLOCK_STEPS) for n in (3, 307, 1000, 5000, 1001)]
    assert blocks == [3, 10, 10, 10, 11]


# ----------------------------------------------------------------------------- noise


@pytest.mark.expensive
def test_measurement_noise():
    from dobjax.scenario import MeasurementNoise

    setup = SETUPS["dob"]
    sc = paper.scenario()
    key = jax.random.PRNGKey(3)

    @jax.jit  # one compile for the noise-free run, one for every noise (the same pytree)
    def run_with(noise):
        return rollout(setup.controller, setup.gains, sc, horizon=0.2, noise=noise)

    clean = run_with(None)
    zero = run_with(MeasurementNoise(jnp.zeros(4), key))
    np.testing.assert_allclose(zero.x, clean.x, rtol=1e-13, atol=1e-14)  # rounding only
    std = jnp.array([1e-3, 1e-2, 1e-3, 1e-2])
    noisy = run_with(MeasurementNoise(std, key))
    again = run_with(MeasurementNoise(std, key))
    other = run_with(MeasurementNoise(std, jax.random.PRNGKey(4)))
    np.testing.assert_array_equal(noisy.x, again.x)  # reproducible from the key
    assert float(jnp.max(jnp.abs(noisy.x - clean.x))) > 1e-6
    assert float(jnp.max(jnp.abs(noisy.x - other.x))) > 1e-6
    assert not bool(noisy.diverged)
    # batched: one key per scenario, vmapped with the scenario
    keys = jax.random.split(key, 3)
    batched = jax.vmap(
        lambda k: rollout_summary(
            setup.controller, setup.gains, sc, horizon=0.2, noise=MeasurementNoise(std, k)
        )
    )(keys)
    assert len(set(np.asarray(batched.sq_error[:, 0]).tolist())) == 3
