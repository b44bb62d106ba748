"""Tests of tuning.methods.adam: the jitted tuning step improves the cost, rejects invalid
evaluations without letting NaN into the variables, and keeps every accepted point feasible.

One compiled step serves every test: the learning rate is a hyperparameter in the optimiser
state (``optax.inject_hyperparams``), so a "deliberately large" learning rate needs no new
compilation. The objective that returns NaN is a cheap stand-in for ``batch_loss`` composed
with the real step on the same state, which is what a NaN on a chosen call does.
"""

import logging
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers import small_objective

from tuning import parameterisation as pz
from tuning.methods import adam as optimise
from tuning.objective import LossInfo

pytestmark = pytest.mark.expensive


def _optimizer():
    return optax.inject_hyperparams(
        lambda learning_rate: optax.chain(optax.clip_by_global_norm(1.0), optax.adam(learning_rate))
    )(learning_rate=0.05)


@pytest.fixture(scope="module")
def tuner():
    """The suite's small objective (helpers.SMALL: 300 steps, a batch of 2) and one step."""
    small = small_objective()
    cfg, obj, scenarios, z0 = small.cfg, small.obj, small.scenarios, small.z0
    optimizer = _optimizer()
    constraints = cfg.constraints
    step = optimise.make_step(obj, optimizer, scenarios, constraints=constraints)

    def init(lr):
        s = optimise.init_state(z0, optimizer)
        lr = jnp.asarray(lr, jnp.float64)
        hp = {**s.opt_state.hyperparams, "learning_rate": lr}
        s = s._replace(opt_state=s.opt_state._replace(hyperparams=hp))
        s = s._replace(good_opt_state=s.opt_state)
        # init_state's good_diverged is a weak int64 that the step returns as int32, which would
        # compile the step twice (test_step_keeps_the_state_types shows it); cast it here.
        return s._replace(good_diverged=jnp.asarray(s.good_diverged, jnp.int32))

    def slack(z):
        return float(
            pz.slack(obj.param, z, max_pole=constraints.max_pole,
                     min_margin=constraints.min_margin)
        )  # fmt: skip

    return dict(cfg=cfg, obj=obj, optimizer=optimizer, scenarios=scenarios, step=step, z0=z0,
                init=init, slack=slack, constraints=constraints, loss=small.loss)  # fmt: skip


def fake_objective(param, cost_fn, diverged=0):
    """An objective whose batch_loss is ``cost_fn(z)`` (no rollout: cheap to compile)."""

    def batch_loss(z, scenarios):
        cost = cost_fn(sum(jnp.sum(v) for v in jax.tree.leaves(z)))
        b = jax.tree.leaves(scenarios)[0].shape[0]
        info = LossInfo(jnp.full((b,), cost), jnp.asarray(diverged), jnp.zeros(2))
        return cost, info

    return SimpleNamespace(batch_loss=batch_loss, param=param, goal_loss=None)


def finite(tree):
    return all(bool(np.all(np.isfinite(np.asarray(v)))) for v in jax.tree.leaves(tree))


def trees_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True)
    )


def test_step_keeps_the_state_types(tuner):
    """A step returns its state with the same shapes, dtypes and weak types as it got them, so
    that the jitted step compiles once (with the project's optimiser and init_state).

    A regression test: ``init_state`` once set ``good_diverged`` as a weakly typed int64 under
    x64, which the step returned as int32, so every tuning run compiled the step twice.
    """
    cfg, obj = tuner["cfg"], tuner["obj"]
    optimizer = optimise.make_optimizer(cfg.optimizer)
    step = optimise.make_step(obj, optimizer, tuner["scenarios"], constraints=tuner["constraints"])
    state = optimise.init_state(tuner["z0"], optimizer)
    out, _ = jax.eval_shape(step, state)
    paths = jax.tree_util.tree_flatten_with_path(state)[0]
    for (path, a), b in zip(paths, jax.tree.leaves(out), strict=True):
        assert (a.shape, a.dtype, a.weak_type) == (b.shape, b.dtype, b.weak_type), (
            jax.tree_util.keystr(path), (a.shape, a.dtype, a.weak_type),
            (b.shape, b.dtype, b.weak_type),
        )  # fmt: skip


def test_five_steps_improve_the_training_cost(tuner):
    step, slack = tuner["step"], tuner["slack"]
    state = tuner["init"](0.05)
    infos = []
    for _ in range(5):
        state, info = step(state)
        infos.append(info)
        assert finite(state.z) and slack(state.z) > 0
    assert int(state.step) == 5
    assert all(bool(i.valid) for i in infos)
    initial = float(infos[0].cost)
    assert float(state.best_cost) < initial
    assert float(state.best_cost) == min(float(i.cost) for i in infos)
    # best_z is the point that had the best cost.
    cost, _ = tuner["loss"](state.best_z, tuner["scenarios"])
    assert float(cost) == pytest.approx(float(state.best_cost), rel=1e-12)
    # The state the step returned is the signature it was compiled for: no second compile.
    compiles = []
    handler = logging.Handler()
    handler.emit = lambda r: "Compiling" in r.getMessage() and compiles.append(r.getMessage())
    logging.getLogger("jax").addHandler(handler)
    try:
        with jax.log_compiles(True):
            jax.block_until_ready(step(state))
    finally:
        logging.getLogger("jax").removeHandler(handler)
    assert compiles == []


@pytest.mark.parametrize(
    ("kind", "cost_fn", "diverged"),
    [
        ("NaN cost", lambda s: jnp.nan + 0.0 * s, 0),
        ("NaN gradient", lambda s: jnp.sqrt(0.0 * s), 0),  # cost 0, d/ds = 0 * inf = NaN
        ("more scenarios diverged", lambda s: 0.0 * s, 1),
    ],
)
def test_an_invalid_evaluation_is_rejected(tuner, kind, cost_fn, diverged):
    """Step 1 valid, step 2 invalid (the chosen call), step 3 valid again: the invalid step
    sends the state back to the last valid point and halves the step scale, and the next step
    retraces step 1's update at half the scale."""
    obj, step, slack = tuner["obj"], tuner["step"], tuner["slack"]
    bad_step = optimise.make_step(
        fake_objective(obj.param, cost_fn, diverged), tuner["optimizer"], tuner["scenarios"],
        constraints=tuner["constraints"],
    )  # fmt: skip
    z0 = tuner["z0"]
    s0 = tuner["init"](0.05)
    s1, i1 = step(s0)
    assert bool(i1.valid) and not trees_equal(s1.z, z0)
    s2, i2 = bad_step(s1)
    assert not bool(i2.valid), kind
    assert np.isnan(float(i2.cost))
    assert trees_equal(s2.z, z0) and trees_equal(s2.good_z, z0)
    assert trees_equal(s2.opt_state, s0.opt_state)
    assert trees_equal(s2.good_opt_state, s0.opt_state)
    assert float(s2.scale) == 0.5 * float(s1.scale) == 0.5
    assert trees_equal(s2.best_z, s1.best_z) and float(s2.best_cost) == float(s1.best_cost)
    assert int(s2.good_diverged) == int(s1.good_diverged) == 0
    assert int(s2.step) == 2
    for s in (s1, s2):
        assert finite(s.z) and finite(s.best_z) and finite(obj.param.to_gains(s.z))
    s3, i3 = step(s2)
    assert bool(i3.valid)
    assert float(i3.cost) == float(i1.cost)  # z0 again, on the same batch
    assert float(s3.scale) == 0.5
    f1 = 0.5 ** int(i1.backtracks)
    f3 = 0.5 * 0.5 ** int(i3.backtracks)
    assert f3 == (0.5 if int(i1.backtracks) == 0 else f1)
    for a, b, c in zip(*(jax.tree.leaves(t) for t in (s3.z, s1.z, z0)), strict=True):
        np.testing.assert_allclose(np.asarray(a) - c, f3 / f1 * (np.asarray(b) - c), rtol=1e-12,
                                   atol=1e-15)  # fmt: skip
    assert slack(s3.z) > 0


def test_backtracking_never_accepts_an_infeasible_point(tuner):
    """With a learning rate of 3 (Adam moves every log-gain by ~3 a step) the raw updates leave
    the feasible set; every point the state holds must still have positive slack."""
    obj, step, slack = tuner["obj"], tuner["step"], tuner["slack"]
    state = tuner["init"](3.0)
    backtracked = 0
    for _ in range(6):
        state, info = step(state)
        for z in (state.z, state.good_z, state.best_z):
            assert finite(z)
            assert slack(z) > 0
        g = obj.param.to_gains(state.z)  # concrete: the design checks would raise if infeasible
        assert finite(g)
        b = int(info.backtracks)
        if b <= optimise.BACKTRACK:
            assert float(info.slack) > 0
        backtracked += b > 0
    assert backtracked > 0  # the constraint was active at least once
    assert np.isfinite(float(state.best_cost))


def test_the_step_from_the_program_cache_is_the_jitted_step(tuner, tmp_path):
    """dobjax tune runs the step through tuning.programs: exported once, loaded by a warm
    start. Both give the jitted step's states bit for bit."""
    from tuning import programs

    step = tuner["step"]
    state = tuner["init"](0.05)
    key = {"program": "test"}
    exported = programs.cached_jit(step, (state,), key=key, folder=tmp_path)
    loaded = programs.cached_jit(step, (state,), key=key, folder=tmp_path)
    a = b = c = state
    for _ in range(2):
        a, info_a = step(a)
        b, info_b = exported(b)
        c, info_c = loaded(c)
        assert trees_equal(a, b) and trees_equal(a, c)
        assert trees_equal(info_a, info_b) and trees_equal(info_a, info_c)
