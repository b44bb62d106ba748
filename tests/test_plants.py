"""Plants as an argument: the two-link arm against an independent implementation, the
documented pendulum (docs/plants.md) run as written, and the errors for a mismatched plant."""

import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dobjax import controllers as ctl
from dobjax.plants import two_link
from dobjax.simulation import rollout, rollout_summary
from tuning import config, registry

DOCS = Path(__file__).resolve().parent.parent / "docs" / "plants.md"


# ------------------------------------------------------------------ two-link arm, independently


def _lagrangian_dynamics(p, x, u, d):
    """``q'' = M^{-1}(u - d - C q' - G - F q')`` from the kinematics: ``M`` from the Jacobians
    of the centres of mass, ``C q'`` from the Christoffel symbols of ``M`` and ``G`` from the
    potential energy, both by automatic differentiation; no formula shared with the module."""
    q, dq = jnp.array([x[0], x[2]]), jnp.array([x[1], x[3]])

    def centres(q):
        a1, a12 = q[0], q[0] + q[1]
        c1 = p.lc1 * jnp.array([jnp.cos(a1), jnp.sin(a1)])
        c2 = p.l1 * jnp.array([jnp.cos(a1), jnp.sin(a1)]) + p.lc2 * jnp.array(
            [jnp.cos(a12), jnp.sin(a12)]
        )
        return c1, c2

    def mass(q):
        J1, J2 = jax.jacfwd(centres)(q)
        w1, w2 = jnp.array([1.0, 0.0]), jnp.array([1.0, 1.0])  # link angular velocities / q'
        return (
            p.m1 * J1.T @ J1
            + p.m2 * J2.T @ J2
            + p.I1 * jnp.outer(w1, w1)
            + p.I2 * jnp.outer(w2, w2)
        )

    def potential(q):
        c1, c2 = centres(q)
        return p.g * (p.m1 * c1[1] + p.m2 * c2[1])

    M = mass(q)
    dM = jax.jacfwd(mass)(q)  # dM[i, j, k] = d M_ij / d q_k
    # (C q')_i = sum_jk (d_k M_ij - 1/2 d_i M_jk) q'_j q'_k
    Cdq = jnp.einsum("ijk,j,k->i", dM, dq, dq) - 0.5 * jnp.einsum("jki,j,k->i", dM, dq, dq)
    G = jax.grad(potential)(q)
    F = jnp.array([p.f1, p.f2]) * dq
    ddq = jnp.linalg.solve(M, u - d - Cdq - G - F)
    return jnp.array([x[1], ddq[0], x[3], ddq[1]])


def _random_params(rng):
    return two_link.TwoLinkParams(*rng.uniform(0.2, 2.0, 9), g=9.81)


def test_two_link_dynamics_match_an_independent_implementation():
    rng = np.random.default_rng(0)
    f = jax.jit(two_link.dynamics)
    ref = jax.jit(_lagrangian_dynamics)
    for _ in range(20):
        p = _random_params(rng)
        x = jnp.asarray(rng.uniform(-3.0, 3.0, 4))
        u, d = jnp.asarray(rng.normal(0, 5, 2)), jnp.asarray(rng.normal(0, 2, 2))
        got, want = np.asarray(f(p, x, u, d)), np.asarray(ref(p, x, u, d))
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * np.max(np.abs(want)))


def test_two_link_inverse_gives_the_commanded_acceleration():
    rng = np.random.default_rng(1)
    for _ in range(10):
        p = _random_params(rng)
        x = jnp.asarray(rng.uniform(-3.0, 3.0, 4))
        v = jnp.asarray(rng.normal(0, 10, 2))
        u = two_link.inverse(p, x, v)
        acc = np.asarray(two_link.dynamics(p, x, u, jnp.zeros(2)))[1::2]
        np.testing.assert_allclose(acc, v, rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(
            np.asarray(two_link.mass_matrix(p, x)) @ acc,
            np.asarray(u) - np.asarray(two_link.inverse(p, x, jnp.zeros(2))),
            rtol=1e-10, atol=1e-9,
        )  # fmt: skip


@pytest.mark.expensive
def test_dob_on_the_two_link_arm_rejects_the_disturbance_better_than_computed_torque():
    sc = two_link.scenario()
    plant = two_link.PLANT
    out = {}
    for name in ("computed_torque", "dob", "sliding_mode"):
        c = registry.controller(name, plant="two_link")
        g = registry.paper_gains(name, "two_link")
        s = jax.jit(
            lambda g, sc, c=c: rollout_summary(c, g, sc, horizon=2.0, dt=1e-3, plant=plant)
        )(g, sc)
        assert not bool(s.diverged), name
        out[name] = np.sqrt(np.asarray(s.sq_error) / 2.0)
    # the DOB estimates the lumped disturbance (bias, 1 Hz, 10 Hz, model mismatch): its error
    # is well below computed torque's on both joints (2.8x and 4.1x at the paper's design)
    assert np.all(out["dob"] * 2.0 < out["computed_torque"]), out


def test_adaptive_refuses_another_plant_and_the_config_says_so():
    with pytest.raises(ValueError, match="regressor"):
        ctl.adaptive(two_link.NOMINAL_PARAMS, plant=two_link.PLANT)
    with pytest.raises(config.ConfigError, match="not available for plant 'two_link'"):
        config.load(overrides={"plant": "two_link", "controller": "adaptive"})


def test_two_link_config_is_complete_and_checks_its_parameters():
    cfg = config.load(overrides={"plant": "two_link"})
    assert set(cfg.distribution.params) == set(two_link.TwoLinkParams._fields)
    assert set(cfg.evaluation.measurement_noise) == {"q1", "dq1", "q2", "dq2"}
    dist = config.distribution(cfg)
    assert type(dist.params) is two_link.TwoLinkParams
    with pytest.raises(config.ConfigError, match=r"unknown config key 'distribution\.params\.M'"):
        config.load(overrides={"plant": "two_link", "distribution": {"params": {"M": 1.0}}})
    with pytest.raises(config.ConfigError, match="'plant' must be one of"):
        config.load(overrides={"plant": "scara"})
    with pytest.raises(config.ConfigError, match=r"\[w_q1, w_q2\]"):
        config.load(overrides={"plant": "two_link", "objective": {"error_weights": [1.0]}})


def test_a_scenario_of_the_wrong_size_is_refused():
    c = registry.controller("dob", plant="two_link")
    sc = two_link.scenario()
    bad = sc._replace(initial_offset=jnp.zeros(6))
    with pytest.raises(ValueError, match="2 degrees of freedom"):
        rollout(c, registry.paper_gains("dob", "two_link"), bad, horizon=0.01, plant=two_link.PLANT)


# ------------------------------------------------------------------ the documented pendulum


def _docs_example() -> str:
    blocks = re.findall(r"```python\n(.*?)```", DOCS.read_text(), flags=re.S)
    (code,) = [b for b in blocks if "PENDULUM" in b]
    return code


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory):
    """The docs' example, executed as written (in a temporary folder: it writes a checkpoint)."""
    import os

    ns: dict = {}
    cwd = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("pendulum"))
    try:
        exec(compile(_docs_example(), str(DOCS), "exec"), ns)
    finally:
        os.chdir(cwd)
        from tuning import plants

        plants._PLANTS.pop("pendulum", None)
    return ns


@pytest.mark.expensive
def test_pendulum_rollout_matches_a_python_loop_of_rk4_steps(pendulum):
    """The closed loop advanced by hand, one RK4 step at a time, on ``closed_loop``'s field."""
    from dobjax.integrate import rk4
    from dobjax.scenario import initial_state, reference_at
    from dobjax.simulation import closed_loop

    ns = pendulum
    traj = ns["traj"]
    assert traj.x.shape == (2001, 2) and not bool(traj.diverged)
    f = closed_loop(ns["controller"], ns["gains"], ns["scenario"], plant=ns["PENDULUM"])
    x0 = initial_state(ns["scenario"])
    c0 = ns["controller"].init(ns["gains"], 0.0, x0, reference_at(ns["scenario"].reference, 0.0))
    step = jax.jit(lambda t, y: rk4(f, t, y, 1e-3))
    y = (x0, c0)
    for k in range(200):
        y, _ = step(jnp.asarray(k * 1e-3), y)
    np.testing.assert_allclose(np.asarray(y[0]), np.asarray(traj.x[200]), rtol=1e-12, atol=1e-12)


@pytest.mark.expensive
def test_pendulum_gradient_matches_finite_differences(pendulum):
    ns = pendulum
    k = np.asarray(ns["gains"].k)
    g = np.asarray(ns["grad_k"])
    cost = jax.jit(ns["cost"])
    for i in range(2):
        h = 1e-5 * k[i]
        e = np.zeros(2)
        e[i] = h
        fd = (float(cost(jnp.asarray(k + e))) - float(cost(jnp.asarray(k - e)))) / (2 * h)
        assert g[i] == pytest.approx(fd, rel=1e-6), i


@pytest.mark.expensive
def test_pendulum_tune_lowers_its_cost_and_held_out_error(pendulum):
    doc = pendulum["doc"]
    per_step = doc["history"]["per_step"]
    assert per_step[-1]["cost"] < 0.5 * per_step[0]["cost"]
    h = doc["heldout"]
    assert h["tuned"]["diverged"] == 0
    assert h["tuned"]["rms_error"][0] < h["start"]["rms_error"][0]
    assert set(doc["gains"]) == {"k1", "k2", "observer_theta", "Q_theta"}
    assert doc["plant"] == "pendulum"
