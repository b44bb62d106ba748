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
:class:`Tuner` is the method as :mod:`tuning.driver` runs it.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from tuning import driver, goals
from tuning import parameterisation as pz
from tuning.methods.spec import Spec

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
    #: with goals (:mod:`tuning.goals`): whether the last valid point met them, whether the best
    #: point does, and the best point's violation; () without goals
    goals: Any = ()


class StepInfo(NamedTuple):
    cost: Array  # () training cost at z (NaN if invalid)
    grad_norm: Array  # () global norm of the raw gradient
    valid: Array  # () bool
    diverged: Array  # () number of diverged training scenarios
    backtracks: Array  # () halvings needed to satisfy the constraints (BACKTRACK+1 = stayed)
    slack: Array  # () constraint slack of the new variables
    rms_error: Array  # (2,) batch-mean per-axis RMS tracking error at z
    goal_slack: Any = ()  # () the least goal constraint at z; () without goals


def make_optimizer(opt) -> optax.GradientTransformation:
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


def init_state(z0, optimizer: optax.GradientTransformation, *, goals: bool = False) -> TuneState:
    opt_state = optimizer.init(z0)
    dtype = jax.tree.leaves(z0)[0].dtype
    extra = ()
    if goals:
        no = jnp.zeros((), bool)
        extra = (no, no, jnp.asarray(jnp.inf, dtype))
    return TuneState(
        step=jnp.zeros((), jnp.int32), z=z0, opt_state=opt_state, good_z=z0,
        good_opt_state=opt_state, scale=jnp.ones((), dtype), best_z=z0,
        best_cost=jnp.asarray(jnp.inf, dtype),
        good_diverged=jnp.asarray(jnp.iinfo(jnp.int32).max, jnp.int32), goals=extra,
    )  # fmt: skip


def _advance(optimizer, slack, state: TuneState, g, valid, better, cost, info, *, goals=None,
             goal_slack=None):  # fmt: skip
    """The step after an evaluation, with or without goals: the optax update from the gradient
    ``g`` (zero for a rejected evaluation), backtracked (halving up to :data:`BACKTRACK` times)
    until ``slack`` of the new variables is positive; the new state (back to the last valid point
    and the scale halved unless ``valid``; the best point where ``better``) and its
    :class:`StepInfo`. ``goals`` is the new state's goal record (:func:`make_goal_step`)."""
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
        **({} if goals is None else {"goals": goals}),
    )
    step_info = StepInfo(
        cost=jnp.where(valid, cost, jnp.nan),
        grad_norm=grad_norm,
        valid=valid,
        diverged=info.diverged,
        backtracks=jnp.where(moved, first, BACKTRACK + 1),
        slack=jnp.where(moved, slacks[first], slack(state.z)),
        rms_error=info.rms_error,
        **({} if goal_slack is None else {"goal_slack": goal_slack}),
    )
    return new_state, step_info


def make_step(objective, optimizer, scenarios, *, constraints):
    """The jitted update ``step(state) -> (state, StepInfo)`` on a fixed training batch (with
    the config's goals, :func:`make_goal_step`)."""
    if objective.goal_loss is not None:
        return make_goal_step(objective, optimizer, scenarios, constraints=constraints)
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
        better = valid & (cost < state.best_cost)
        return _advance(optimizer, slack, state, g, valid, better, cost, info)

    return step


#: The feasibility phase minimises the goals' shortfall below this (as L-BFGS's).
GOAL_MARGIN = 0.01


def make_goal_step(objective, optimizer, scenarios, *, constraints):
    """:func:`make_step` with goals (:mod:`tuning.goals`), from one rollout of the batch that
    gives the cost and the goals' constraints ``c``:

    - while the last valid point misses a goal (a start outside), the gradient is that of the
      goals' violation (:func:`tuning.goals.violation`): the feasibility phase;
    - once a valid point meets them, the goals join the log-barrier (``-log c``, weighted as the
      structural constraints'), and an evaluation that misses one is rejected as a divergence
      is: back to the last valid point, the step scale halved;
    - the best point is the lowest cost among those that meet every goal, before any that do
      not (those by their violation).
    """
    param = objective.param
    limits = dict(max_pole=constraints.max_pole, min_margin=constraints.min_margin)
    mu = constraints.barrier

    def slack(z):
        return pz.slack(param, z, **limits)

    def loss(z, scenarios):
        cost, info, c = objective.goal_loss(z, scenarios)
        inside = jnp.all(c > 0.0)
        tiny = jnp.finfo(c.dtype).tiny
        bar = pz.barrier(param, z, **limits) - jnp.sum(jnp.log(jnp.maximum(c, tiny)))
        kept = cost + mu * jax.lax.stop_gradient(cost) * bar
        short, _ = goals.violation(c, GOAL_MARGIN)
        return jnp.where(inside, kept, short), (cost, info, c, short)

    @jax.jit
    def step(state: TuneState):
        good_met, best_met, best_short = state.goals
        (_, (cost, info, c, short)), g = jax.value_and_grad(loss, has_aux=True)(state.z, scenarios)
        inside = jnp.all(c > 0.0)
        valid = (
            jnp.isfinite(cost) & _finite_tree(g) & jnp.all(jnp.isfinite(c))
            & (info.diverged <= state.good_diverged) & (inside | ~good_met)
        )  # fmt: skip
        better = valid & jnp.where(
            inside, ~best_met | (cost < state.best_cost), ~best_met & (short < best_short)
        )
        goal_state = (
            jnp.where(valid, inside, good_met),
            jnp.where(better, inside, best_met),
            jnp.where(better, jnp.where(inside, 0.0, short), best_short),
        )
        return _advance(
            optimizer, slack, state, g, valid, better, cost, info, goals=goal_state,
            goal_slack=jnp.min(c),
        )  # fmt: skip

    return step


class State(NamedTuple):
    """The driver's state of an Adam run: the step's state and what the summary needs of the
    steps taken (the first valid cost, the rejected evaluations)."""

    tune: TuneState
    initial_cost: float | None
    rejected: int


class Tuner:
    """Adam as a :class:`tuning.driver.Method`: one jitted step (:func:`make_step`) a step.

    ``step`` is that function, to be compiled by its ``compile(state)`` (as
    :func:`tuning.programs.cached_jit` returns it); ``start`` its state at ``z0``
    (:func:`init_state`); ``steps`` the budget (``optimizer.steps``), ``batch`` the training
    batch.
    """

    name = "adam"

    def __init__(self, step, start: TuneState, z0, *, steps: int, batch: int):
        self._step, self._start, self.z0, self.total, self.batch = step, start, z0, steps, batch

    def compile(self) -> None:
        self._step.compile(self._start)

    def init(self) -> State:
        return State(self._start, None, 0)

    def done(self, state: State) -> str | None:
        return "steps" if int(state.tune.step) >= self.total else None

    def step(self, state: State) -> tuple[State, driver.Step]:
        tune, info = self._step(state.tune)
        done = int(tune.step)
        row = {
            "step": done, "cost": float(info.cost), "grad_norm": float(info.grad_norm),
            "valid": bool(info.valid), "diverged": int(info.diverged),
            "backtracks": int(info.backtracks), "slack": float(info.slack),
            "rms_error": np.asarray(info.rms_error).tolist(), "rollouts": done * self.batch,
        }  # fmt: skip
        if not isinstance(info.goal_slack, tuple):  # with goals: the least goal constraint
            row["goal_slack"] = float(info.goal_slack)
        if not row["valid"]:  # the file writes its cost (NaN) as null: say why
            row["rejected"] = _rejection(row, int(tune.good_diverged))
        initial = state.initial_cost
        if initial is None and row["valid"]:
            initial = row["cost"]
        new = State(tune, initial, state.rejected + (not row["valid"]))
        text = f"cost {row['cost']:.4g} |grad| {row['grad_norm']:.3g}"
        return new, driver.Step(row, done, done, text)

    def result(self, state: State) -> tuple[Any, dict[str, Any]]:
        tune, valid = state.tune, state.initial_cost is not None
        # host arrays: the step's outputs are committed to a device, and gains made from them
        # would be another signature to the held-out evaluation than the start's (a second
        # compile)
        z = jax.tree.map(np.asarray, tune.best_z if np.isfinite(float(tune.best_cost)) else self.z0)
        summary = {
            "method": "adam",
            "steps": self.total,
            "rollouts": self.total * self.batch,
            "initial_cost": state.initial_cost,
            "final_cost": float(tune.best_cost) if valid else None,
            "rejected_steps": state.rejected,
        }
        return z, summary

    def save(self, state: State) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        leaves = jax.tree.leaves(state.tune)
        arrays = {f"leaf_{i}": np.asarray(v) for i, v in enumerate(leaves)}
        return arrays, {"initial_cost": state.initial_cost, "rejected": state.rejected}

    def load(self, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> State:
        leaves, treedef = jax.tree.flatten(self._start)
        if len(arrays) != len(leaves):
            raise ValueError(f"{len(arrays)} arrays, expected {len(leaves)}")
        new = [jnp.asarray(driver.array(arrays, f"leaf_{i}", t), dtype=t.dtype)
               for i, t in enumerate(leaves)]  # fmt: skip
        tune = jax.tree.unflatten(treedef, new)
        return State(tune, meta["initial_cost"], int(meta["rejected"]))


def _rejection(row: dict, good_diverged: int) -> str:
    """Why the step rejected its evaluation (:func:`make_step`)."""
    if row["diverged"] > good_diverged:
        return (
            f"{row['diverged']} training scenarios diverged, more than the {good_diverged} "
            "of the last valid point"
        )
    if row.get("goal_slack", 1.0) <= 0.0 and np.isfinite(row["grad_norm"]):
        return "a goal is missed (goal_slack <= 0) where the last valid point met every goal"
    if not np.isfinite(row["grad_norm"]):
        return "the gradient is not finite"
    return "the cost is not finite"


# ----------------------------------------------------------------------------- the method spec


def make(problem, z0) -> Tuner:
    """Adam on the problem's training batch from the variables ``z0``: its jitted step
    (:func:`make_step`, on the problem's ``batch_loss`` or ``goal_loss``) through the program
    cache."""
    from tuning import programs

    cfg, train = problem.cfg, problem.training
    optimizer = make_optimizer(cfg.optimizer)
    state = init_state(z0, optimizer, goals=problem.goal_loss is not None)
    step = make_step(problem, optimizer, train, constraints=cfg.constraints)
    step = programs.cached_jit(
        step, (state,), key={"program": "tune_step", **problem.program_key()},
        compiler_options=programs.quick_compile_options(),
    )  # fmt: skip
    return Tuner(step, state, z0, steps=cfg.optimizer.steps, batch=cfg.training.batch)


SPEC = Spec(
    "adam", "Adam (optax) on the gradient, with a log-barrier on the constraints; its "
    "settings are the optimizer section's", make, budget=("optimizer", "steps"),
)  # fmt: skip
