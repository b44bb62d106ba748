"""Gradient-based tuning: optax on the objective, one jitted step, constraints kept by backtracking.

One call of the step function (:func:`make_step`) evaluates the cost and its reverse-mode
gradient on the training batch, then

- if the cost or the gradient is not finite, or more training scenarios diverged than at the
  last valid point, rejects the evaluation: the variables and optimiser state go back to the
  last valid point and the step scale halves, so no NaN ever reaches the gains;
- otherwise takes the optax update, and backtracks along it (halving up to ten times) until the
  new variables satisfy the constraints of :mod:`tuning.parameterisation` (correction gain
  margin, largest pole); if no fraction does, it stays where it is.

The gradient is that of ``cost * (1 + barrier * B(z))`` with ``B`` the log-barrier of the
constraints (:func:`tuning.parameterisation.barrier`) and the factor ``cost`` held constant:
near a constraint the update slides along it instead of stalling against it. Costs reported
and compared are the plain tracking cost.

The result is the best valid point seen (lowest training cost). The state is a pytree of arrays,
so a checkpoint is the state itself and resuming is bit-for-bit the uninterrupted run.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax import Array

from tuning import parameterisation as pz
from tuning.objective import Objective
from tuning.schema import ConstraintsConfig, OptimizerConfig

BACKTRACK = 10


class TuneState(NamedTuple):
    step: Array  # () int32
    z: Any  # the variables evaluated next
    opt_state: Any
    good_z: Any  # the last variables whose evaluation was valid
    good_opt_state: Any
    scale: Array  # () step-scale factor, halved at each rejected evaluation
    best_z: Any
    best_cost: Array  # () lowest valid training cost seen
    good_diverged: Array  # () diverged training scenarios at the last valid point


class StepInfo(NamedTuple):
    cost: Array  # () training cost at z (NaN if invalid)
    grad_norm: Array  # () global norm of the raw gradient
    valid: Array  # () bool
    diverged: Array  # () number of diverged training scenarios
    backtracks: Array  # () halvings needed to satisfy the constraints (BACKTRACK+1 = stayed)
    slack: Array  # () constraint slack of the new variables
    rms_error: Array  # (2,) batch-mean per-axis RMS tracking error at z


def make_optimizer(opt: OptimizerConfig) -> optax.GradientTransformation:
    """Gradient clipping then Adam, with a constant or warmup-cosine learning rate."""
    lr = opt.learning_rate
    if opt.schedule == "cosine":
        schedule = optax.warmup_cosine_decay_schedule(
            init_value=0.1 * lr,
            peak_value=lr,
            warmup_steps=max(1, opt.warmup_steps),
            decay_steps=max(opt.steps, opt.warmup_steps + 1, 2),
            end_value=0.05 * lr,
        )
    else:
        schedule = lr
    return optax.chain(optax.clip_by_global_norm(opt.clip_norm), optax.adam(schedule))


def _select(pred, a, b):
    return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)


def _finite_tree(tree) -> Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(tree)]))


def init_state(z0, optimizer: optax.GradientTransformation) -> TuneState:
    opt_state = optimizer.init(z0)
    dtype = jax.tree.leaves(z0)[0].dtype
    return TuneState(
        step=jnp.zeros((), jnp.int32), z=z0, opt_state=opt_state, good_z=z0,
        good_opt_state=opt_state, scale=jnp.ones((), dtype), best_z=z0,
        best_cost=jnp.asarray(jnp.inf, dtype),
        good_diverged=jnp.asarray(jnp.iinfo(jnp.int32).max, jnp.int32),
    )  # fmt: skip


def make_step(objective: Objective, optimizer, scenarios, *, constraints: ConstraintsConfig):
    """The jitted update ``step(state) -> (state, StepInfo)`` on a fixed training batch."""
    param = objective.param

    limits = dict(max_pole=constraints.max_pole, min_margin=constraints.min_margin)
    mu = constraints.barrier

    def slack(z):
        return pz.slack(param, z, **limits)

    def loss(z, scenarios):
        cost, info = objective.batch_loss(z, scenarios)
        total = cost + mu * jax.lax.stop_gradient(cost) * pz.barrier(param, z, **limits)
        return total, (cost, info)

    @jax.jit
    def step(state: TuneState):
        (_, (cost, info)), g = jax.value_and_grad(loss, has_aux=True)(state.z, scenarios)
        valid = jnp.isfinite(cost) & _finite_tree(g) & (info.diverged <= state.good_diverged)
        grad_norm = optax.tree.norm(g)
        g = _select(valid, g, jax.tree.map(jnp.zeros_like, g))
        updates, new_opt = optimizer.update(g, state.opt_state, state.z)
        fractions = state.scale * 0.5 ** jnp.arange(BACKTRACK + 1, dtype=state.scale.dtype)

        def candidate(f):
            return jax.tree.map(lambda z, u: z + f * u, state.z, updates)

        slacks = jax.vmap(lambda f: slack(candidate(f)))(fractions)
        ok = slacks > 0.0
        first = jnp.argmax(ok)
        moved = jnp.any(ok)
        z_new = _select(moved, candidate(fractions[first]), state.z)
        better = valid & (cost < state.best_cost)
        new_state = TuneState(
            step=state.step + 1,
            z=_select(valid, z_new, state.good_z),
            opt_state=_select(valid, new_opt, state.good_opt_state),
            good_z=_select(valid, state.z, state.good_z),
            good_opt_state=_select(valid, state.opt_state, state.good_opt_state),
            scale=jnp.where(valid, state.scale, 0.5 * state.scale),
            best_z=_select(better, state.z, state.best_z),
            best_cost=jnp.where(better, cost, state.best_cost),
            good_diverged=jnp.where(valid, info.diverged, state.good_diverged).astype(jnp.int32),
        )
        step_info = StepInfo(
            cost=jnp.where(valid, cost, jnp.nan),
            grad_norm=grad_norm,
            valid=valid,
            diverged=info.diverged,
            backtracks=jnp.where(moved, first, BACKTRACK + 1),
            slack=jnp.where(moved, slacks[first], slack(state.z)),
            rms_error=info.rms_error,
        )
        return new_state, step_info

    return step
