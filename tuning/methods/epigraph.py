"""Worst-case tuning as an epigraph: ``objective.aggregate: "max"`` under L-BFGS.

The worst case of the training batch, ``max_i J_i(z)``, is not differentiable where two
scenarios share the maximum, which is where its minimum usually lies: a gradient method on it
zig-zags between the scenarios. Its epigraph form is smooth,

    minimise t   subject to   J_i(z) <= t  (every training scenario i),  c(z) >= 0,

with ``c`` the structural constraints (:func:`tuning.parameterisation.constraints`). The
costs are taken in logarithms (``log J_i <= log t``: the same minimiser, and constraints of the
same scale while the worst cost falls by orders of magnitude). Since ``t`` can always be set to
the current worst cost, it is eliminated, and each iteration is a sequential-quadratic-
programming step for the minimax problem (Han's method):

    minimise_d  max_i (l_i + g_i.d) + d.B d / 2   subject to   c_j + a_j.d >= r_j

with ``l_i = log J_i``, ``g_i`` its gradient, ``a_j`` the constraints' Jacobian and ``r_j`` the
lbfgs ``target`` (a constraint nearer its bound is led back out; if that finds no step, it is only
held where it is, ``r_j = c_j``, as in :func:`tuning.lbfgs.direction`). It is a small QP,
solved on the host by an interior-point method (:func:`solve_qp`); its multipliers
are ``lam`` on the simplex (one weight per scenario) and ``mu >= 0`` (one per constraint), and
the step is ``d = -B^-1 (G^T lam - A^T mu)``. A line search halves the step until the worst cost
falls by ``C1`` times the model's predicted decrease and the trial meets every constraint (one
that does not is rejected from its slack alone, never rolled out, as in :mod:`tuning.lbfgs`);
a full step that leaves a linearised constraint first tries its second-order correction (the
least-norm step back onto it, :func:`_correction`), against the Maratos effect.
``B`` is a damped BFGS approximation (Powell's damping keeps it positive definite) of the
Hessian of the Lagrangian ``sum lam_i l_i - sum mu_j c_j``, from the change of its gradient
along the step; the variables are few (14 for the DOB), so ``B`` is dense.

One evaluation is one rollout of the training batch with each scenario's gradient (a vmapped
``value_and_grad`` over the scenarios: the cost of the mean's gradient). A diverged scenario
costs ``objective.divergence_penalty`` and gives no gradient; as in :mod:`tuning.lbfgs` the
points are ordered by ``(diverged, worst cost)`` and the model holds the scenarios that did not
diverge. The run ends when the iterations are used up, the model predicts a relative decrease of
the worst cost below :data:`DECREASE_TOL` (``"grad_tol"``: the minimax problem's first-order
conditions), the worst cost has fallen by less than a fraction ``stall_tol`` over
``stall_iterations`` iterations, or a search from a fresh ``B`` finds no decrease.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from tuning.methods import lbfgs
from tuning.methods.lbfgs import C1, Settings
from tuning.methods.spec import Spec

#: Stop when the model's predicted decrease of ``log max J`` is below this.
DECREASE_TOL = 1e-9


class ScenarioEvaluation(NamedTuple):
    """One rollout of the training batch at one point (host numpy)."""

    cost: np.ndarray  # (B,) each scenario's cost J_i (the penalty where it diverged)
    grad: np.ndarray  # (B, n) its gradient (zero where it diverged)
    diverged: np.ndarray  # (B,) bool
    rms_error: np.ndarray  # (axes,) mean over the scenarios that did not diverge

    @property
    def finite(self) -> bool:
        ok = ~self.diverged
        return bool(np.all(np.isfinite(self.cost[ok])) and np.all(np.isfinite(self.grad[ok])))

    @property
    def worst(self) -> float:
        """The objective: the worst cost, the penalty if a scenario diverged."""
        return float(np.max(self.cost))

    @property
    def worst_survivor(self) -> float:
        """The worst cost of the scenarios that did not diverge (what the model lowers)."""
        ok = ~self.diverged
        return float(np.max(self.cost[ok])) if ok.any() else np.inf


class Start(NamedTuple):
    """One start at an iteration boundary: the point, its evaluation, the constraints and
    their Jacobian there, the Hessian model, the counters and the recent worst costs."""

    x: np.ndarray
    ev: ScenarioEvaluation
    c: np.ndarray
    A: np.ndarray
    B: np.ndarray  # (n, n) BFGS model of the Lagrangian's Hessian (log costs)
    fresh: bool  # B is the scaled identity it starts from
    iteration: int
    evaluations: int
    infeasible: int
    costs: np.ndarray  # the last worst costs, for the stall test
    reason: str | None

    @property
    def f(self) -> float:
        return self.ev.worst

    @property
    def diverged(self) -> int:
        return int(np.sum(self.ev.diverged))


def _logs(ev: ScenarioEvaluation):
    """The log costs and their gradients of the scenarios that did not diverge."""
    ok = ~ev.diverged
    cost = np.maximum(ev.cost[ok], 1e-300)
    return np.log(cost), ev.grad[ok] / cost[:, None], ok


def _identity(ev: ScenarioEvaluation, n: int, first_step: float) -> np.ndarray:
    """``B`` at a fresh start: the scaled identity whose first step along the worst scenario's
    log-cost gradient has the length ``first_step``."""
    logs, grads, _ = _logs(ev)
    g = grads[np.argmax(logs)] if logs.size else np.zeros(n)
    return max(float(np.linalg.norm(g)), 1e-12) / first_step * np.eye(n)


class QPSolution(NamedTuple):
    d: np.ndarray  # the step
    lam: np.ndarray  # (k,) scenario weights, on the simplex
    mu: np.ndarray  # (m,) constraint multipliers, >= 0
    model: float  # max_i (l_i + g_i.d): the model's worst log cost after the step


def solve_qp(logs, grads, c, A, B, *, r, iterations: int = 100, tol: float = 1e-11):
    """The step of one iteration (see the module docstring), or ``None`` when the constraints'
    targets cannot be met (the QP is infeasible): the QP in ``x = (d, t)``,

        minimise  t + d.B d / 2   subject to   l_i + g_i.d <= t,   c_j + a_j.d >= r_j,

    by a primal-dual interior-point method with Mehrotra's predictor-corrector (dense: a few
    dozen rows and columns). The scenario rows' multipliers are ``lam`` (they sum to one),
    the constraint rows' ``mu``."""
    k, n = grads.shape
    m = c.size
    # C x <= h with x = (d, t)
    C = np.zeros((k + m, n + 1))
    C[:k, :n], C[:k, n] = grads, -1.0
    C[k:, :n] = -A
    h = np.concatenate([-logs, c - r])
    P = np.zeros((n + 1, n + 1))
    P[:n, :n] = B
    q = np.zeros(n + 1)
    q[n] = 1.0
    x = np.zeros(n + 1)
    x[n] = float(np.max(logs)) + 1.0
    s = np.maximum(h - C @ x, 1.0)
    z = np.ones(k + m)
    scale = 1.0 + float(np.max(np.abs(logs))) + float(np.max(np.abs(c), initial=0.0))

    with np.errstate(all="ignore"):  # an infeasible QP drives s to zero: caught below
        return _ipm(logs, grads, C, h, P, q, x, s, z, scale, iterations, tol)


def _ipm(logs, grads, C, h, P, q, x, s, z, scale, iterations, tol):
    k, n = grads.shape
    rows = C.shape[0]

    def newton(rd, rp, rc):
        W = z / s
        M = P + C.T @ (W[:, None] * C)
        dx = np.linalg.solve(M, -rd - C.T @ (W * rp + rc / s))
        dz = W * (C @ dx + rp) + rc / s
        ds = (rc - s * dz) / z
        return dx, ds, dz

    def longest(v, dv):
        neg = dv < 0
        return min(1.0, float(np.min(-v[neg] / dv[neg]))) if neg.any() else 1.0

    for _ in range(iterations):
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(z))):
            return None
        rd = P @ x + q + C.T @ z
        rp = C @ x + s - h
        mu_gap = float(s @ z) / rows
        if max(np.max(np.abs(rd)), np.max(np.abs(rp))) <= tol * scale and mu_gap <= tol * scale:
            break
        try:
            dx, ds, dz = newton(rd, rp, -s * z)
            alpha = min(longest(s, ds), longest(z, dz))
            mu_aff = float((s + alpha * ds) @ (z + alpha * dz)) / rows
            sigma = (mu_aff / mu_gap) ** 3
            dx, ds, dz = newton(rd, rp, -s * z - ds * dz + sigma * mu_gap)
        except np.linalg.LinAlgError:
            return None
        alpha = 0.99 * min(longest(s, ds), longest(z, dz))
        x, s, z = x + alpha * dx, s + alpha * ds, z + alpha * dz
    else:
        return None
    d = x[:n]
    return QPSolution(d, z[:k].copy(), z[k:].copy(), float(np.max(logs + grads @ d)))


def _lagrangian_grad(ev: ScenarioEvaluation, A, lam_full: np.ndarray, mu: np.ndarray):
    """``sum lam_i grad l_i - A^T mu`` at an evaluation; ``lam_full`` one weight per scenario
    of the batch (zero for those not in the model)."""
    ok = ~ev.diverged
    cost = np.maximum(ev.cost[ok], 1e-300)
    return (lam_full[ok] / cost) @ ev.grad[ok] - A.T @ mu


def new_start(x, ev: ScenarioEvaluation, c, A, settings: Settings) -> Start:
    n = np.asarray(x).size
    return Start(
        x=np.asarray(x, float), ev=ev, c=np.asarray(c, float), A=np.asarray(A, float),
        B=_identity(ev, n, settings.first_step), fresh=True, iteration=0, evaluations=1,
        infeasible=0, costs=np.full(settings.stall_iterations + 1, np.inf),
        reason="iterations" if settings.iterations == 0 else None,
    )  # fmt: skip


def iterate(
    st: Start,
    settings: Settings,
    constraint_fn: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    evaluate_fn: Callable[[np.ndarray], ScenarioEvaluation],
) -> tuple[Start, dict]:
    """One iteration of one start: the QP's step, the search along it, the model's update."""
    n = st.x.size
    B, fresh = st.B, st.fresh
    trials = infeasible = evaluations = 0
    accepted = None
    back = True  # first aim every constraint back out to ``target``; then only hold it
    while True:
        logs, grads, ok = _logs(st.ev)
        r = np.full_like(st.c, settings.target) if back else np.minimum(st.c, settings.target)
        qp = solve_qp(logs, grads, st.c, st.A, B, r=r)
        worst = float(np.max(logs))
        if qp is None:  # the targets cannot be met to first order: hold the constraints
            if back:
                back = False
                continue
            qp = QPSolution(np.zeros(n), np.zeros(logs.size), np.zeros(st.c.size), worst)
        predicted = qp.model - worst  # < 0: the model's decrease of log max J
        if not predicted < -DECREASE_TOL:
            if back and np.any(st.c < settings.target):  # no descent that moves back out
                back = False
                continue
            break
        t = 1.0
        for _ in range(settings.linesearch_steps):
            trial = st.x + t * qp.d
            trials += 1
            c, A = (np.asarray(a, float) for a in constraint_fn(trial))
            if not np.all(c > r) and t == 1.0:
                # the second-order correction: the least-norm step (in B's metric) back onto
                # the linearised constraints the full step left, before shortening it
                fixed = trial + _correction(st.A, B, c, r)
                cf, Af = (np.asarray(a, float) for a in constraint_fn(fixed))
                trials += 1
                if np.all(cf > 0.0):
                    trial, c, A = fixed, cf, Af
            if not np.all(c > 0.0):
                infeasible += 1
                t *= 0.5
                continue
            ev = evaluate_fn(trial)
            evaluations += 1
            fewer = int(np.sum(ev.diverged)) < st.diverged
            same = int(np.sum(ev.diverged)) == st.diverged
            if ev.finite and (
                fewer or (same and np.log(ev.worst_survivor) <= worst + C1 * t * predicted)
            ):
                accepted = (trial, ev, c, A, t)
                break
            t *= 0.5
        if accepted is not None:
            break
        if back and np.any(st.c < settings.target):
            back = False
            continue
        if fresh:
            break
        B, fresh, back = _identity(st.ev, n, settings.first_step), True, True  # a fresh B
    spent = dict(
        iteration=st.iteration + 1, evaluations=st.evaluations + evaluations,
        infeasible=st.infeasible + infeasible,
    )  # fmt: skip
    if accepted is None:
        reason = "grad_tol" if not predicted < -DECREASE_TOL else "line_search_failed"
        new = st._replace(B=B, fresh=fresh, reason=reason, **spent)
        return new, _row(new, qp, predicted, step=0.0, trials=trials)
    x1, ev1, c1, A1, t = accepted
    lam = np.zeros(st.ev.cost.size)
    lam[ok] = qp.lam
    lam = np.where(ev1.diverged, 0.0, lam)
    s = x1 - st.x
    y = _lagrangian_grad(ev1, A1, lam, qp.mu) - _lagrangian_grad(st.ev, st.A, lam, qp.mu)
    if int(np.sum(ev1.diverged)) != st.diverged:
        B1, fresh1 = _identity(ev1, n, settings.first_step), True
        costs = np.full_like(st.costs, np.inf)
        costs[-1] = ev1.worst_survivor
    else:
        B1, fresh1 = _damped_bfgs(B, s, y), False
        costs = np.concatenate([st.costs[1:], [ev1.worst_survivor]])
    new = Start(x=x1, ev=ev1, c=c1, A=A1, B=B1, fresh=fresh1, costs=costs, reason=None, **spent)
    reason = None
    if new.iteration >= settings.iterations:
        reason = "iterations"
    elif np.isfinite(costs[0]) and costs[0] - costs[-1] <= settings.stall_tol * abs(costs[0]):
        reason = "stalled"
    new = new._replace(reason=reason)
    return new, _row(new, qp, predicted, step=t, trials=trials)


def _correction(A: np.ndarray, B: np.ndarray, c: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The least-norm step ``p`` (norm ``p.B p``) with ``A_W p = r_W - c_W`` on the constraints
    ``W`` below their target ``r`` at a trial whose values are ``c``."""
    W = np.flatnonzero(c < r)
    if W.size == 0:
        return np.zeros(A.shape[1])
    AW = A[W]
    HA = np.linalg.solve(B, AW.T)
    lam = np.linalg.lstsq(AW @ HA, r[W] - c[W], rcond=None)[0]
    return HA @ lam


def _damped_bfgs(B: np.ndarray, s: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The BFGS update of ``B`` by the pair ``(s, y)``, with Powell's damping: ``y`` is moved
    towards ``B s`` until ``s.y >= 0.2 s.B s``, so that ``B`` stays positive definite."""
    Bs = B @ s
    sBs = float(s @ Bs)
    if not sBs > 0.0:
        return B
    sy = float(s @ y)
    if sy < 0.2 * sBs:
        theta = 0.8 * sBs / (sBs - sy)
        y = theta * y + (1.0 - theta) * Bs
        sy = float(s @ y)
    B = B - np.outer(Bs, Bs) / sBs + np.outer(y, y) / sy
    return (B + B.T) / 2


def _row(st: Start, qp: QPSolution, predicted: float, *, step: float, trials: int) -> dict:
    return {
        "iteration": st.iteration,
        "cost": st.f,
        "grad_norm": float(-predicted),  # the model's predicted decrease of log max J
        "step": float(step),
        "trials": int(trials),
        "evaluations": st.evaluations,
        "infeasible_trials": st.infeasible,
        "diverged": st.diverged,
        "slack": float(st.c.min()) if st.c.size else None,
        "worst_survivor": st.ev.worst_survivor,
        "worst_scenario": int(np.argmax(np.where(st.ev.diverged, -np.inf, st.ev.cost))),
        "active_scenarios": int(np.sum(qp.lam > 1e-6)),
        "mean_cost": float(np.mean(st.ev.cost)),
        "rms_error": np.asarray(st.ev.rms_error, float).tolist(),
        "reason": st.reason,
    }


class State(NamedTuple):
    starts: list[Start]
    rollouts: int
    initial: list[float]


class Tuner(lbfgs.Tuner):
    """The epigraph method as a :class:`tuning.driver.Method`: :class:`tuning.lbfgs.Tuner`'s
    construction, compile, end and summary, each start in turn one :func:`iterate` a step.
    ``constraint_fn(x) -> (c, A)`` and ``evaluate_fn(x) -> ScenarioEvaluation`` take one
    point; ``points()`` the starting points."""

    name = "epigraph"

    @staticmethod
    def _best(starts) -> int:
        return _best(starts)

    def init(self) -> State:
        from tuning.driver import InfeasibleStart

        starts = []
        for x in np.asarray(self._points()):
            c, A = self._constraints(x)
            ev = self._evaluate(x)
            if not ev.finite:
                raise InfeasibleStart(f"the cost or its gradient is not finite at start {x}")
            starts.append(new_start(x, ev, c, A, self.settings))
        return State(starts, len(starts) * self.batch, [st.f for st in starts])

    def step(self, state: State):
        from tuning.driver import Step

        starts, rows = list(state.starts), {}
        rollouts = state.rollouts
        for i, st in enumerate(starts):
            if st.reason is None:
                starts[i], rows[i] = iterate(st, self.settings, self._constraints, self._evaluate)
                rollouts += (starts[i].evaluations - st.evaluations) * self.batch
        best = _best(starts)
        done = max(st.iteration for st in starts)
        row = rows.get(best) or next(iter(rows.values()))
        row = {**row, "iteration": done, "start": best, "costs": [st.f for st in starts],
               "reasons": [st.reason for st in starts], "rollouts": rollouts}  # fmt: skip
        text = f"worst {row['cost']:.4g} decrease {row['grad_norm']:.3g}"
        return State(starts, rollouts, state.initial), Step(row, done, done, text)

    def result(self, state: State):
        best, summary = self._summary(state)
        return self._unravel(state.starts[best].x), summary

    def save(self, state: State):
        arrays = {}
        for i, st in enumerate(state.starts):
            for k, v in st._asdict().items():
                if k == "ev":
                    for f, a in v._asdict().items():
                        arrays[f"s{i}_ev_{f}"] = np.asarray(a)
                elif k != "reason":
                    arrays[f"s{i}_{k}"] = np.asarray(v)
        meta = {"reasons": [st.reason for st in state.starts], "rollouts": state.rollouts,
                "initial": state.initial}  # fmt: skip
        return arrays, meta

    def load(self, arrays, meta) -> State:
        starts = []
        for i, reason in enumerate(meta["reasons"]):
            ev = ScenarioEvaluation(
                *(np.array(arrays[f"s{i}_ev_{f}"]) for f in ScenarioEvaluation._fields)
            )
            fields = {"reason": reason, "ev": ev}
            for k in Start._fields:
                if k not in fields:
                    v = arrays[f"s{i}_{k}"]
                    fields[k] = v.item() if v.ndim == 0 else np.array(v)
            starts.append(Start(**fields))
        return State(starts, int(meta["rollouts"]), list(meta["initial"]))


def _best(starts: list[Start]) -> int:
    """The start with the fewest diverged scenarios, then the lowest worst cost."""
    return min(range(len(starts)), key=lambda i: (starts[i].diverged, starts[i].ev.worst_survivor))


# ----------------------------------------------------------------------------- the method spec


def programs(problem, x0, unravel):
    """The two programs of this method for one point, through the program cache:
    ``constraints(x) -> (c, A)`` and ``evaluate(x) -> (J, G, diverged, rms_error)``, each
    training scenario's cost and gradient from one vmapped ``value_and_grad`` over the batch."""
    import jax
    import jax.numpy as jnp

    from tuning import programs as progs

    train = problem.training

    def con(x):
        return problem.constraints(unravel(x))

    @jax.jit
    def constraints(x):
        return con(x), jax.jacfwd(con)(x)

    def one(x, scenario):  # the cost of one scenario: a batch of one
        cost, info = problem.batch_loss(unravel(x), jax.tree.map(lambda a: a[None], scenario))
        return cost, info

    @jax.jit
    def evaluate(x):
        (J, info), G = jax.vmap(
            jax.value_and_grad(one, has_aux=True), in_axes=(None, 0)
        )(x, train)  # fmt: skip
        diverged = info.diverged > 0
        ok = (~diverged).astype(J.dtype)[:, None]
        rms = jnp.sum(ok * info.rms_error, axis=0) / jnp.maximum(jnp.sum(ok), 1.0)
        return J, G, diverged, rms

    key = problem.program_key()
    constraints = progs.cached_jit(
        constraints, (x0,), key={"program": "epigraph_constraints", **key}
    )
    evaluate = progs.cached_jit(
        evaluate, (x0,), key={"program": "epigraph_evaluate", **key},
        compiler_options=progs.quick_compile_options(),
    )  # fmt: skip
    return constraints, evaluate


def make(problem, z0) -> Tuner:
    """The epigraph on the problem's training batch from the variables ``z0``."""
    import jax
    import jax.numpy as jnp
    from jax.flatten_util import ravel_pytree

    cfg = problem.cfg
    x0, unravel = ravel_pytree(z0)
    constraints, evaluate = programs(problem, x0, unravel)
    x0 = jnp.asarray(x0)

    def compile_programs():
        constraints.compile(x0)
        evaluate.compile(x0)

    def constraint_fn(x):
        return tuple(np.asarray(a, float) for a in constraints(jnp.asarray(x)))

    def evaluate_fn(x):
        J, G, diverged, rms = (np.asarray(a) for a in evaluate(jnp.asarray(x)))
        return ScenarioEvaluation(J.astype(float), G.astype(float), diverged, rms)

    def points():
        return lbfgs.start_points(
            x0, cfg, lambda X: (np.stack([np.asarray(constraints(x)[0]) for x in X]), None)
        )

    return Tuner(
        Settings.from_config(cfg.lbfgs), constraint_fn=constraint_fn,
        evaluate_fn=evaluate_fn, points=points,
        unravel=lambda x: jax.tree.map(np.asarray, unravel(jnp.asarray(x))),
        batch=cfg.training.batch, compile=compile_programs,
    )  # fmt: skip


def _check(cfg) -> str | None:
    if cfg.objective.aggregate != "max":
        return (
            'optimizer.method "epigraph" minimises the worst training scenario: it needs '
            f'objective.aggregate "max", not "{cfg.objective.aggregate}"'
        )
    if cfg.goals:
        return (
            'goals need optimizer.method lbfgs, adam or cmaes: "epigraph" tunes the worst case '
            "without goals"
        )
    return None


SPEC = Spec(
    "epigraph", "the worst training scenario as an epigraph, by L-BFGS's settings "
    '(objective.aggregate "max")', make, budget=("lbfgs", "iterations"),
    parallel=lambda cfg: (cfg.lbfgs.starts, f", {cfg.lbfgs.starts} starts"), check=_check,
)  # fmt: skip
