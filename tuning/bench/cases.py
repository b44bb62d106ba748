"""What the benchmark measures: the batches of scenarios and the programs that run them."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dobjax import paper
from dobjax.plant import ArmParams
from dobjax.simulation import ClosedLoop, SaveFinal, SaveSummary, num_steps, simulate
from tuning import config, registry
from tuning.problem import Problem
from tuning.sharding import batch_sharding

DT = 1e-3
SPREAD = 0.1  # plant parameters uniform in [1 - SPREAD, 1 + SPREAD] times the paper's

#: What dobjax's forward rows compute: the end state (the baselines' work), or the summary.
OUTPUTS = ("final_state", "summary")


def make_batch(batch: int, *, seed: int = 0, spread: float = SPREAD, dtype=None):
    """``batch`` copies of the paper's scenario, each plant parameter but g scaled by an
    independent factor uniform in ``[1 - spread, 1 + spread]``; leading batch axis."""
    rng = np.random.default_rng(seed)
    base = paper.scenario()
    factors = rng.uniform(1.0 - spread, 1.0 + spread, (len(ArmParams._fields) - 1, batch))
    true = paper.TRUE_PARAMS
    params = ArmParams(
        *(jnp.asarray(float(v) * f) for v, f in zip(true[:-1], factors, strict=True)),
        g=jnp.full(batch, float(true.g)),
    )
    sc = base._replace(params=params)
    leaves = {
        "reference": base.reference,
        "disturbance": base.disturbance,
        "initial_offset": base.initial_offset,
    }
    for name, tree in leaves.items():
        sc = sc._replace(
            **{name: jax.tree.map(lambda a: jnp.broadcast_to(a, (batch, *jnp.shape(a))), tree)}
        )
    sc = cast(sc, dtype) if dtype is not None else sc
    return shard(sc)


def shard(tree, axis: int = 0):
    """Spreads the batch axis (``axis`` of every leaf) over every local device when it divides.

    The command line exposes one CPU device per core (:mod:`tuning.runtime`), so a jitted batch
    then runs on every core, as ``dobjax evaluate`` does; the diffrax baseline gets the same.
    With one device this is the identity.
    """
    batch = jax.tree.leaves(tree)[0].shape[axis]

    def put(a):
        sharding = batch_sharding(batch, a.ndim, axis)
        return a if sharding is None else jax.device_put(a, sharding)

    return jax.tree.map(put, tree)


def cast(tree, dtype):
    """Every leaf of ``tree`` as a jax array of ``dtype``."""
    return jax.tree.map(lambda a: jnp.asarray(a, dtype), tree)


def dob_setup():
    """The DOB of the paper: ``(controller, gains, dt)``."""
    s = paper.setups()["dob"]
    return s.controller, s.gains, s.dt


def steps(horizon: float, dt: float) -> int:
    return num_steps(horizon, dt)


def forward_fn(horizon: float, dt: float = DT, output: str = "summary"):
    """``jit(f)(gains, scenarios)``: dobjax's batched forward rollout, returning the
    ``Summary`` (``output="summary"``) or the ``FinalState`` (``"final_state"``)."""
    controller, _, _ = dob_setup()
    loop = ClosedLoop(controller)
    record = {"summary": SaveSummary, "final_state": SaveFinal}[output]()

    def run(gains, scenarios):
        return jax.vmap(lambda s: simulate(loop, gains, s, horizon=horizon, dt=dt, record=record))(
            scenarios
        )

    return jax.jit(run)


def grad_problem(horizon: float, *, checkpoint=True, dt: float = DT, value: bool = False):
    """The tuner's cost and its variables: ``(jit(value_and_grad(loss)), z0)``, or with
    ``value`` also ``jit(loss)``: ``(vg, z0, loss)``.

    ``loss(z, scenarios)`` is ``tuning.objective``'s batch tracking cost, the gains coming from
    ``z`` through the DOB parameterisation (``make_dob_gains``: Lyapunov and K_o solves).
    """
    obj, z0 = dob_objective(horizon, dt=dt, checkpoint=checkpoint)
    vg = jax.jit(jax.value_and_grad(lambda z, s: obj.batch_loss(z, s)[0]))
    if value:
        return vg, z0, jax.jit(lambda z, s: obj.batch_loss(z, s)[0])
    return vg, z0


def dob_objective(horizon: float, *, dt: float = DT, checkpoint="auto"):
    """The tuner's objective for the DOB on ``horizon`` and the paper's gains as its variables:
    ``(objective, z0)``."""
    cfg = config.load(
        None, {"simulation": {"horizon": horizon, "dt": dt, "checkpoint": checkpoint}}
    )
    obj = Problem.of(cfg)
    return obj, obj.param.from_gains(registry.paper_gains("dob"))
