"""Quasi-Newton tuning: L-BFGS with a line search that never leaves the feasible set.

The default method of ``dobjax tune``. The variables are a handful of numbers (14 for the DOB),
so the quasi-Newton algebra runs on the host in numpy, around two compiled programs:

- ``slack(X)``: the constraint slack (:func:`tuning.parameterisation.slack`) of a stack of
  points, cheap;
- ``evaluate(X)``: the plain tracking cost, its reverse-mode gradient, the number of diverged
  training scenarios and the per-axis RMS error of a stack of points, one rollout per
  training scenario and point.

Each iteration takes the L-BFGS direction ``d = -H g`` (two-loop recursion over the last
``memory`` pairs ``s = x+ - x``, ``y = g+ - g``; the first iteration and every restart take
``H = (first_step / |g|) I``, a step along ``-g`` of length ``first_step``) and searches along
it, from ``t = 1``, for a step ``t`` that satisfies the strong Wolfe conditions

    f(x + t d) <= f(x) + c1 t g.d        (sufficient decrease)
    |g(x + t d).d| <= c2 |g.d|           (curvature)

by bracketing. A trial bounds the step from above when it fails the first condition, when its
cost or gradient is not finite, when its gradient norm grew more than ``grad_growth``-fold (the
adaptive loop's sensitivities can blow up), when more training scenarios diverge than at ``x``,
when its slope along ``d`` is steeply positive, or when it violates a constraint; one whose
slope is still steeply negative bounds it from below. A trial with fewer diverged scenarios is
taken at once, as a decrease of ``(diverged, cost)`` in lexicographic order (the cost of the
survivors can exceed the divergence penalty), and the memory starts again beyond such a jump.

Constraints. A trial that violates one is rejected from its slack alone: it is never rolled
out, so the tuner never evaluates, accepts or returns gains outside the feasible set (no
barrier is involved), and the next trial aims inside the boundary rather than at it. The
direction itself keeps every constraint, linearised, at least ``target`` from its bound
(:func:`direction`, an active-set projection of the quasi-Newton step: the QP of a sequential
quadratic programming step with the L-BFGS model), so that the iterates slide along a bound
instead of stalling against it, and turn away from one they would cross. A constraint far from
its bound binds only where the step would take it there: the margin of the DOB's correction
gain falls from 1.05 to 0 within a step of 0.02 from the paper's gains. A search cut short by
a constraint takes its first step with sufficient decrease. A pair enters the memory only when
``s.y > 0``, which keeps ``H`` positive definite.

The run ends, always with the best point evaluated and a reason, when the iterations are used
up, the gradient norm falls below ``grad_tol``, the cost has fallen by less than a fraction
``stall_tol`` over ``stall_iterations`` iterations, or a search along ``-g`` from a fresh
memory finds no decrease (``"line_search_failed"``).

Multi-start: ``N`` starting points run in lock step, their trial points evaluated as one
vmapped batch (N x training batch rollouts); the best final point wins. Iterations are
synchronised across the starts, so a checkpoint at an iteration boundary holds every start
whole, and resuming repeats the uninterrupted run bit for bit. :class:`Tuner` is the method as
:mod:`tuning.driver` runs it, one :func:`run_iteration` a step.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from tuning.keys import _KEY, MAX_ITERATIONS, SPREAD, SPREAD_MAX, Flag, Number, Section, key
from tuning.methods.spec import Spec

#: The most L-BFGS memory pairs and line-search trials.
MAX_LBFGS = 1000


@dataclass(frozen=True)
class LbfgsConfig(Section):
    iterations: int = key(
        150,
        Number(nonneg=True, whole=True, limit=(MAX_ITERATIONS, "the history keeps a row per step")),
        "L-BFGS's budget of iterations",
    )
    memory: int = key(
        10,
        Number(
            positive=True, whole=True,
            limit=(MAX_LBFGS, "the pairs of vectors L-BFGS keeps, allocated up front"),
        ),
        "curvature pairs kept",
    )  # fmt: skip
    linesearch_steps: int = key(
        20,
        Number(positive=True, whole=True, limit=(MAX_LBFGS, "the trials of one line search")),
        "most trials of one line search",
    )
    first_step: float = key(0.1, Number(positive=True), "length of the first iteration's step")
    grad_tol: float = key(1e-10, Number(nonneg=True), "stop when the gradient's norm is below")
    stall_tol: float = key(
        1e-4, Number(nonneg=True), "relative decrease of the cost that counts as progress"
    )
    stall_iterations: int = key(
        5, Number(positive=True, whole=True), "stop after this many iterations without progress"
    )
    starts: int = key(
        1, Number(positive=True, whole=True),
        "starting points run in one batch (the start and seeded perturbations), the best kept",
    )  # fmt: skip
    start_spread: float = key(
        0.3,
        Number(nonneg=True, within=(0.0, SPREAD_MAX, SPREAD)),
        "standard deviation of the starts' perturbations of the free variables",
    )
    goal_stall_tol: float = key(
        1e-3, Number(nonneg=True),
        "with goals, once inside them: the relative decrease that counts as progress (a "
        "goal's boundary is curved, and steps along it are short)",
    )  # fmt: skip
    feasibility_axes: bool = key(
        True, Flag(),
        "with goals, a start outside them moves only the variables of the axes (inputs) whose "
        "goals it misses until it meets them",
    )  # fmt: skip


#: Why a start stopped; ``None`` while it runs.
REASONS = (
    "iterations",
    "grad_tol",
    "stalled",
    "line_search_failed",
)

C1 = 1e-4  # sufficient decrease
C2 = 0.9  # curvature (0.9 is the usual choice for quasi-Newton methods)


class Evaluation(NamedTuple):
    """What one rollout batch says of one point (host numpy)."""

    cost: float
    grad: np.ndarray  # (n,)
    diverged: int
    rms_error: np.ndarray  # (2,)
    #: (k,) the goals' constraints ``1 - stat / bound`` (:mod:`tuning.goals`), None without goals
    goals: np.ndarray | None = None
    goal_jac: np.ndarray | None = None  # (k, n) their Jacobian

    @property
    def finite(self) -> bool:
        return bool(np.isfinite(self.cost) and np.all(np.isfinite(self.grad)))


def _push(S, Y, pairs, s, y):
    S = np.concatenate([S[1:], s[None]])
    Y = np.concatenate([Y[1:], y[None]])
    return S, Y, min(pairs + 1, S.shape[0])


class Start(NamedTuple):
    """The state of one start at an iteration boundary (everything needed to go on)."""

    x: np.ndarray  # (n,) current point (feasible, evaluated)
    f: float  # its cost
    g: np.ndarray  # (n,) its gradient
    diverged: int
    rms_error: np.ndarray  # (2,)
    c: np.ndarray  # (m,) constraints at x (tuning.parameterisation.constraints), all > 0
    J: np.ndarray  # (m, n) their Jacobian
    S: np.ndarray  # (m, n) memory of steps, oldest first; rows beyond `pairs` unused
    Y: np.ndarray  # (m, n) memory of gradient changes
    pairs: int  # pairs held
    iteration: int
    evaluations: int  # rollout batches spent by this start
    infeasible: int  # trial points rejected by their slack (never rolled out)
    costs: np.ndarray  # (stall_iterations + 1,) the last costs, for the stall test
    reason: str | None  # why it stopped; None while running
    #: (k,) the goals' constraints at x (:mod:`tuning.goals`; empty without goals) and (k, n)
    #: their Jacobian. While one is <= 0 the start is in its feasibility phase: ``f`` and ``g``
    #: are then the violation's (:func:`_merit`), not the cost's.
    gc: np.ndarray = np.zeros(0)
    gJ: np.ndarray = np.zeros((0, 0))
    #: (n,) in the feasibility phase, 1 for the variables it may move (those of the axes whose
    #: goals the start misses, ``Settings.variable_axes``), 0 for the others; empty: all
    fmask: np.ndarray = np.zeros(0)

    @property
    def outside_goals(self) -> bool:
        """In the feasibility phase: a goal is not met at ``x``."""
        return bool(self.gc.size and not np.all(self.gc > 0.0))


#: Constraints below this count as active in the projected gradient.
ACTIVE = 0.1
#: The direction lets a constraint come down to this, no closer.
TARGET = 2e-3
#: A trial whose gradient norm grew more than this is rejected.
GRAD_GROWTH = 1e6
#: The feasibility phase minimises the goals' shortfall below this (aims 1% inside each bound).
GOAL_MARGIN = 0.01


def _declared_defaults() -> LbfgsConfig:
    """The ``lbfgs`` section at its declared defaults: the one set of defaults."""
    return LbfgsConfig(**{f.name: f.metadata[_KEY].default for f in fields(LbfgsConfig)})


_DEFAULT = _declared_defaults()


class Settings(NamedTuple):
    """The algorithm's settings: those of the config's ``lbfgs`` section (their defaults are
    the config's, :func:`from_config` takes a section), and three constants that are not config
    keys (:data:`ACTIVE`, :data:`TARGET`, :data:`GRAD_GROWTH`)."""

    iterations: int = _DEFAULT.iterations
    memory: int = _DEFAULT.memory
    linesearch_steps: int = _DEFAULT.linesearch_steps
    first_step: float = _DEFAULT.first_step  # length of the first step along -g
    grad_tol: float = _DEFAULT.grad_tol
    active: float = ACTIVE
    target: float = TARGET
    grad_growth: float = GRAD_GROWTH
    stall_tol: float = _DEFAULT.stall_tol
    stall_iterations: int = _DEFAULT.stall_iterations
    goal_stall_tol: float = _DEFAULT.goal_stall_tol
    #: the axis of each free variable and of each goal constraint: the feasibility phase then
    #: moves only the variables of the axes whose goals the start misses (None: every variable)
    variable_axes: tuple | None = None
    row_axes: tuple | None = None

    @classmethod
    def from_config(cls, c: LbfgsConfig) -> Settings:
        """The settings of a config's ``lbfgs`` section (the constants at their values)."""
        return cls(**{k: getattr(c, k) for k in cls._fields if hasattr(c, k)})


def _merit(ev: Evaluation, feasibility: bool) -> Evaluation:
    """The evaluation as the phase sees it: in the feasibility phase its cost and gradient are
    those of the goals' violation (:func:`tuning.goals.violation`, below :data:`GOAL_MARGIN`)."""
    if not feasibility or ev.goals is None:
        return ev
    from tuning.goals import violation

    v, dv = violation(np.asarray(ev.goals, float), GOAL_MARGIN)
    return ev._replace(cost=float(v), grad=np.asarray(ev.goal_jac, float).T @ dv)


def _goals_met(ev: Evaluation) -> bool:
    return ev.goals is None or bool(np.all(np.asarray(ev.goals) > 0.0))


def feasibility_mask(gc, settings: Settings) -> np.ndarray:
    """The variables a start's feasibility phase moves: those of the axes of the goal
    constraints it misses (:attr:`Settings.variable_axes`); empty (every variable) without the
    axes, or when every axis misses one."""
    if settings.variable_axes is None or settings.row_axes is None:
        return np.zeros(0)
    missed = {int(a) for a, c in zip(settings.row_axes, np.asarray(gc), strict=True) if c <= 0}
    mask = np.isin(np.asarray(settings.variable_axes), sorted(missed)).astype(float)
    return np.zeros(0) if not missed or mask.all() else mask


def _masked(ev: Evaluation, mask: np.ndarray) -> Evaluation:
    """The merit's gradient in the variables the feasibility phase moves."""
    return ev if not mask.size else ev._replace(grad=np.asarray(ev.grad) * mask)


def new_start(x, ev: Evaluation, c, J, settings: Settings) -> Start:
    n = x.size
    m = settings.memory
    goal = {}
    if ev.goals is not None:
        goal = dict(gc=np.asarray(ev.goals, float), gJ=np.asarray(ev.goal_jac, float))
        if not _goals_met(ev):
            goal["fmask"] = feasibility_mask(ev.goals, settings)
        ev = _masked(_merit(ev, not _goals_met(ev)), goal.get("fmask", np.zeros(0)))
    return Start(
        x=np.asarray(x, float), f=float(ev.cost), g=np.asarray(ev.grad, float),
        diverged=int(ev.diverged), rms_error=np.asarray(ev.rms_error, float),
        c=np.asarray(c, float), J=np.asarray(J, float),
        S=np.zeros((m, n)), Y=np.zeros((m, n)), pairs=0, iteration=0, evaluations=1,
        infeasible=0, costs=np.full(settings.stall_iterations + 1, np.inf),
        reason="iterations" if settings.iterations == 0 else None, **goal,
    )  # fmt: skip


def _two_loop(v: np.ndarray, S: np.ndarray, Y: np.ndarray, pairs: int) -> np.ndarray:
    """``H v``: the L-BFGS inverse-Hessian estimate of the ``pairs`` newest rows of ``S`` and
    ``Y`` (oldest first) applied to ``v``, with ``H0 = (s.y / y.y) I`` of the newest pair."""
    q = np.array(v, float)
    if pairs == 0:
        return q
    S, Y = S[-pairs:], Y[-pairs:]
    rho = 1.0 / np.einsum("ij,ij->i", S, Y)
    alpha = np.zeros(pairs)
    for i in range(pairs - 1, -1, -1):
        alpha[i] = rho[i] * (S[i] @ q)
        q -= alpha[i] * Y[i]
    r = q * ((S[-1] @ Y[-1]) / (Y[-1] @ Y[-1]))
    for i in range(pairs):
        beta = rho[i] * (Y[i] @ r)
        r += S[i] * (alpha[i] - beta)
    return r


def direction(
    g: np.ndarray, H, c: np.ndarray, J: np.ndarray, *, active: float, target: float
) -> tuple[np.ndarray, np.ndarray]:
    """The quasi-Newton step ``d`` and the projected gradient, with the nearly active
    constraints kept.

    Minimises the model ``g.d + d.B d / 2`` (``B = H^-1``) subject to ``c_j + J_j d >= r_j``
    for every constraint with ``c_j < active`` (the tuner passes ``inf``: all of them), where
    ``r_j = min(c_j, target)``: a constraint may come down to ``target`` but no closer to its
    bound, and one already closer stays where it is to first order. A small active-set loop:
    the equality-constrained step over a working set ``W`` is ``d = H (J_W^T lam - g)`` with
    ``(J_W H J_W^T) lam = J_W H g + (r - c)_W``; a constraint with ``lam < 0`` leaves ``W``,
    the most violated one joins it.
    """
    Hg = H(g)
    d = -Hg
    near = np.flatnonzero(c < active)
    if near.size == 0:
        return d, g
    d, pg = _kept(g, Hg, H, J, near, target - c)
    if float(g @ d) < 0.0:
        return d, pg
    # moving back out to the target costs more than the model gains: only stay put
    return _kept(g, Hg, H, J, near, np.minimum(c, target) - c)


def _kept(g, Hg, H, J, near, rhs_all):
    """The active-set loop of :func:`direction` for ``J_j d >= rhs_j``, ``j`` in ``near``."""
    W: list[int] = []
    # the working set of ``d`` and its multipliers: W and the last lstsq's multipliers may
    # move on after ``d`` was formed (a constraint joined, or one left and the loop ran out)
    used: list[int] = []
    lam_used = np.zeros(0)
    HJ = {j: H(J[j]) for j in near}
    for _ in range(2 * near.size + 1):
        if W:
            JW = J[W]
            M = JW @ np.stack([HJ[j] for j in W], axis=1)
            lam = np.linalg.lstsq(M, JW @ Hg + rhs_all[W], rcond=None)[0]
            if np.any(lam < 0):
                W.pop(int(np.argmin(lam)))
                continue
            d = -Hg + np.stack([HJ[j] for j in W], axis=1) @ lam
            used, lam_used = list(W), lam
        else:
            d = -Hg
            used, lam_used = [], np.zeros(0)
        gap = J[near] @ d - rhs_all[near]
        gap[[k for k, j in enumerate(near) if j in W]] = 0.0
        worst = int(np.argmin(gap))
        if gap[worst] >= -1e-12 * (1.0 + np.abs(rhs_all[near]).max()):
            break
        W.append(int(near[worst]))
    pg = g - (J[used].T @ lam_used if used else 0.0)
    return d, pg


class Trial(NamedTuple):
    """What the driver says of a trial point: its constraints, their Jacobian, and its
    evaluation, which is ``None`` when a constraint is violated (it was not rolled out)."""

    c: np.ndarray
    J: np.ndarray
    ev: Evaluation | None


class _Found(NamedTuple):
    t: float
    x: np.ndarray
    trial: Trial
    wolfe: bool


def _inside(c0: np.ndarray, c1: np.ndarray, target: float, outside: int) -> float:
    """The fraction of a step that violated a constraint at which to try next: where each
    constraint that fell below its aim ``min(target, c0 / 2)``, interpolated linearly between
    the start (``c0``) and the trial (``c1``), comes down to that aim; at most 0.9, halved for
    every further trial outside (a constraint can fall off a cliff: the K_o margin drops to 0
    where two eigenvalues of the estimator error system meet), at least 0.05."""
    aim = np.minimum(target, 0.5 * c0)
    low = c1 < aim
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(np.isfinite(c1), (c0 - aim) / (c0 - c1), 0.5)
    frac = float(np.min(frac[low])) if low.any() else 0.5
    return min(max(frac, 0.05), 0.9 * 0.5 ** (outside - 1))


def _search(st: Start, d: np.ndarray, t: float, settings: Settings, count: list[int],
            accept=None, correct=None):  # fmt: skip
    """Strong Wolfe bracketing along ``d`` from ``st`` (a generator of trial points, sent
    :class:`Trial` back). Returns the accepted step, or ``None`` when no trial had sufficient
    decrease. ``count`` accumulates ``[trials, infeasible trials]``.

    A trial outside the feasible set bounds the step from above, and the next trial aims
    inside the boundary, not at it (:func:`_inside`). ``accept(ev)``, if given, takes a trial
    at once (the feasibility phase: one that meets every goal). ``correct(trial)``, if given,
    is the second-order correction of a trial rolled out and rejected by a goal (a step back
    onto the goals from the trial point, :func:`_correction`): the corrected point is tried
    next and taken if it is feasible with sufficient decrease.
    """
    gd = float(st.g @ d)
    lo, hi = 0.0, np.inf
    bounded = False  # a trial violated a constraint: the step is limited by the feasible set
    outside = 0  # trials outside the feasible set so far
    best: _Found | None = None  # the best trial with sufficient decrease
    for _ in range(settings.linesearch_steps):
        x = st.x + t * d
        trial: Trial = yield x
        count[0] += 1
        ev = trial.ev
        if ev is None:  # outside the feasible set: never rolled out
            count[1] += 1
            dx = None if correct is None else correct(trial)
            if dx is not None:
                fixed = yield x + dx
                count[0] += 1
                e2 = fixed.ev
                if e2 is None:
                    count[1] += 1
                elif e2.finite and e2.diverged <= st.diverged and e2.cost <= st.f + C1 * t * gd:
                    return _Found(t, x + dx, fixed, False)
            hi, bounded = t, True
            outside += 1
            shorter = t * _inside(st.c, trial.c, settings.target, outside)
            t = shorter if shorter > lo else 0.5 * (lo + t)
            continue
        if ev.finite and np.linalg.norm(ev.grad) > settings.grad_growth * np.linalg.norm(st.g):
            # a gradient that blew up (the adaptive loop's sensitivities can grow without
            # bound): the model of the cost is useless there, so the step is too long
            hi = t
            t = 0.5 * (lo + hi)
            continue
        if accept is not None and ev.finite and ev.diverged <= st.diverged and accept(ev):
            return _Found(t, x, trial, False)
        if ev.finite and ev.diverged < st.diverged:
            # fewer training scenarios diverge: a decrease of the merit (diverged, cost) taken
            # in lexicographic order, whatever the cost of the others did
            return _Found(t, x, trial, False)
        decrease = ev.finite and ev.diverged <= st.diverged and ev.cost <= st.f + C1 * t * gd
        if not decrease:
            hi = t
            if ev.finite and np.isfinite(ev.cost) and ev.diverged <= st.diverged:
                # the minimum of the quadratic through f(0), f'(0) and f(t), safeguarded
                q = -gd * t * t / (2.0 * (ev.cost - st.f - gd * t))
                t = min(max(q, lo + 0.1 * (t - lo)), lo + 0.5 * (t - lo))
            else:
                t = 0.5 * (lo + hi)
            continue
        slope = float(ev.grad @ d)
        if slope > -C2 * gd:  # past the minimum along d (or a gradient that blew up): shorter
            hi = t
            t = 0.5 * (lo + hi)
            continue
        if bounded or slope >= C2 * gd:
            # a feasibility-limited step has sufficient decrease and is taken as it is
            return _Found(t, x, trial, not bounded)
        lo = t
        if best is None or ev.cost < best.trial.ev.cost:
            best = _Found(t, x, trial, False)
        t = 0.5 * (lo + hi) if np.isfinite(hi) else 2.0 * lo
    return best


class _View(NamedTuple):
    """How an iteration sees a start with goals: the constraints its direction keeps, how a
    trial reads, and which trial the search takes at once."""

    start: Start  # with c and J those the direction keeps
    trial: Callable[[Trial], Trial] | None
    accept: Callable[[Evaluation], bool] | None


def _view(st: Start) -> _View:
    """Without goals the start as it is. In the feasibility phase the structural constraints
    only, a trial's cost and gradient those of the goals' violation, and a trial that meets
    every goal taken at once. Once inside, the goals join the constraints: a trial that
    violates one reads as outside the feasible set (after its rollout)."""
    if not st.gc.size:
        return _View(st, None, None)
    if st.outside_goals:
        mask = st.fmask

        def merit(trial: Trial) -> Trial:
            if trial.ev is None:
                return trial
            ev = _masked(_merit(trial.ev, True), mask)
            return trial._replace(ev=ev, J=trial.J * mask if mask.size else trial.J)

        sv = st if not mask.size else st._replace(g=st.g * mask, J=st.J * mask)
        return _View(sv, merit, _goals_met)
    k, n = st.gJ.shape

    def joined(trial: Trial) -> Trial:
        ev = trial.ev
        if ev is None:  # outside a structural constraint: its goals are unknown
            gc, gJ = np.full(k, np.inf), np.zeros((k, n))
        else:
            gc, gJ = np.asarray(ev.goals, float), np.asarray(ev.goal_jac, float)
        c, J = np.concatenate([trial.c, gc]), np.concatenate([trial.J, gJ])
        return Trial(c, J, ev if ev is not None and _goals_met(ev) else None)

    both = st._replace(c=np.concatenate([st.c, st.gc]), J=np.concatenate([st.J, st.gJ]))
    return _View(both, joined, None)


def _correction(sv: Start, H, m: int, target: float):
    """The second-order correction of a trial that met the structural constraints (the first
    ``m``) and missed a goal: the step ``H J_W^T lam`` of least ``H^-1`` norm that brings
    each goal below ``target`` at the trial back to ``target``, and each structural constraint
    below ``target`` back to ``min(c, target)`` of the start, to first order with the Jacobian
    at the start (the goals curve away from their tangent, so that a step along it leaves
    them)."""

    def correct(trial: Trial):
        c1 = np.asarray(trial.c, float)
        if not (np.all(np.isfinite(c1)) and np.all(c1[:m] > 0.0)):
            return None
        goals = m + np.flatnonzero(c1[m:] < target)
        if goals.size == 0:
            return None
        # the structural constraints below target at the trial come back to where they were
        # (or to target), so that the correction does not trade a goal for a pole bound
        aim = np.minimum(sv.c, target)
        aim[m:] = target
        W = np.concatenate([np.flatnonzero(c1[:m] < target), goals])
        JW = sv.J[W]
        HJ = np.stack([H(row) for row in JW], axis=1)
        lam = np.linalg.lstsq(JW @ HJ, aim[W] - c1[W], rcond=None)[0]
        return HJ @ lam

    return correct


def _mapped(search, read: Callable[[Trial], Trial] | None, seen: dict):
    """The search generator with each trial sent back through ``read``; ``seen`` maps the
    id of a trial as read to the trial as sent."""
    if read is None:
        return (yield from search)
    try:
        x = next(search)
        while True:
            trial = yield x
            mine = read(trial)
            seen[id(mine)] = (mine, trial)
            x = search.send(mine)
    except StopIteration as stop:
        return stop.value


def iterate(st: Start, settings: Settings):
    """One iteration of one start, as a generator of trial points (see :class:`Trial`).

    Returns the start after the iteration and a row for the history. With goals a start in
    its feasibility phase minimises their violation, under the structural constraints; once
    inside, it minimises the cost with the goals among its constraints (:func:`_view`).
    """
    restarted = False
    count = [0, 0]
    S, Y, pairs = st.S, st.Y, st.pairs
    view = _view(st)
    seen: dict = {}
    sv = view.start  # the start as the direction and the search see it
    while True:
        if pairs:

            def H(v, S=S, Y=Y, pairs=pairs):
                return _two_loop(v, S, Y, pairs)
        else:  # along -g, scaled so that the model's step has the length ``first_step``
            tau = settings.first_step / max(float(np.linalg.norm(st.g)), 1e-300)

            def H(v, tau=tau):
                return tau * np.asarray(v, float)

        # every constraint enters the model, linearised: a far one binds only where the step
        # would take it below ``target`` (the margin of the DOB's correction gain falls from
        # 1.05 to 0 within a step of 0.02 from the paper's gains)
        d, pg = direction(st.g, H, sv.c, sv.J, active=np.inf, target=settings.target)
        if float(np.linalg.norm(pg)) <= settings.grad_tol:
            found = "converged"
            break
        if not float(st.g @ d) < 0.0 and pairs:  # no descent: a poor memory, start it again
            S, Y, pairs = np.zeros_like(S), np.zeros_like(Y), 0
            restarted = True
            continue
        if not float(st.g @ d) < 0.0:
            found = None  # the constraints leave no descent direction
            break
        correct = None
        if view.trial is not None and not st.outside_goals:
            correct = _correction(sv, H, st.c.size, settings.target)
        found = yield from _mapped(
            _search(sv, d, 1.0, settings, count, view.accept, correct), view.trial, seen
        )
        if (found is not None and pairs and st.outside_goals and not restarted
                and st.f - found.trial.ev.cost <= settings.stall_tol * abs(st.f)):  # fmt: skip
            # the feasibility phase's merit has kinks (a peak over time, the worst of a goal
            # batch): a memory that learnt a kink's curvature gives steps that barely move;
            # once more from a fresh memory before the stall test sees it
            S, Y, pairs = np.zeros_like(S), np.zeros_like(Y), 0
            restarted = True
            continue
        if found is not None or pairs == 0:
            break
        # the quasi-Newton direction found no decrease: once more from a fresh memory
        S, Y, pairs = np.zeros_like(S), np.zeros_like(Y), 0
        restarted = True
    it = st.iteration + 1
    spent = dict(
        iteration=it, evaluations=st.evaluations + count[0] - count[1],
        infeasible=st.infeasible + count[1],
    )  # fmt: skip
    if found is None or found == "converged":
        reason = "grad_tol" if found else "line_search_failed"
        new = st._replace(**spent, reason=reason)
        return new, _row(new, pg, step=0.0, trials=count[0], wolfe=False, restarted=restarted)
    trial = found.trial
    goal = {}
    switched = False
    if view.trial is not None:  # goals: the trial as sent, and the phase it is in
        trial = seen[id(found.trial)][1]
        inside = _goals_met(trial.ev)
        switched = st.outside_goals and inside
        goal = dict(gc=np.asarray(trial.ev.goals, float), gJ=np.asarray(trial.ev.goal_jac, float),
                    fmask=st.fmask)  # fmt: skip
        ev = _merit(trial.ev, not inside)
        if not inside:
            ev = _masked(ev, st.fmask)
    else:
        ev = trial.ev
    s, y = found.x - st.x, ev.grad - st.g
    if ev.diverged != st.diverged or switched:
        # another function beyond the jump (or the cost after the violation): forget the old
        # curvature
        S, Y, pairs = np.zeros_like(S), np.zeros_like(Y), 0
    elif float(s @ y) > 1e-12 * float(np.linalg.norm(s) * np.linalg.norm(y)):
        S, Y, pairs = _push(S, Y, pairs, s, y)
    if ev.diverged != st.diverged or switched:  # the stall test starts again after a jump
        costs = np.full_like(st.costs, np.inf)
        costs[-1] = float(ev.cost)
    else:
        costs = np.concatenate([st.costs[1:], [float(ev.cost)]])
    new = Start(
        x=found.x, f=float(ev.cost), g=np.asarray(ev.grad, float), diverged=int(ev.diverged),
        rms_error=np.asarray(ev.rms_error, float), c=np.asarray(trial.c, float),
        J=np.asarray(trial.J, float), S=S, Y=Y, pairs=pairs, costs=costs, reason=None,
        **spent, **goal,
    )  # fmt: skip
    nv = _view(new).start
    _, pg = direction(new.g, lambda v: v, nv.c, nv.J, active=settings.active, target=0.0)
    reason = None
    if it >= settings.iterations:
        reason = "iterations"
    elif float(np.linalg.norm(pg)) <= settings.grad_tol:
        reason = "grad_tol"
    elif np.isfinite(costs[0]) and costs[0] - costs[-1] <= _stall_tol(new, settings) * abs(
        costs[0]
    ):  # fmt: skip
        reason = "stalled"
    new = new._replace(reason=reason)
    return new, _row(new, pg, step=found.t, trials=count[0], wolfe=found.wolfe,
                     restarted=restarted)  # fmt: skip


def _stall_tol(st: Start, settings: Settings) -> float:
    """The stall test's relative decrease: ``goal_stall_tol`` once a start with goals meets
    them, ``stall_tol`` otherwise."""
    if st.gc.size and not st.outside_goals:
        return max(settings.stall_tol, settings.goal_stall_tol)
    return settings.stall_tol


def _row(st: Start, pg, *, step: float, trials: int, wolfe: bool, restarted: bool) -> dict:
    return {
        "iteration": st.iteration,
        "cost": st.f,
        "grad_norm": float(np.linalg.norm(st.g)),
        "projected_grad_norm": float(np.linalg.norm(pg)),
        "step": float(step),
        "trials": int(trials),
        "wolfe": bool(wolfe),
        "restarted": bool(restarted),
        "evaluations": st.evaluations,
        "infeasible_trials": st.infeasible,
        "diverged": st.diverged,
        "slack": float(st.c.min()),
        "rms_error": st.rms_error.tolist(),
        "reason": st.reason,
        **_goal_row(st),
    }


def _goal_row(st: Start) -> dict:
    """The row's goal entries: the phase and the least goal constraint (none without goals)."""
    if not st.gc.size:
        return {}
    phase = "feasibility" if st.outside_goals else "optimisation"
    return {"phase": phase, "goal_slack": float(st.gc.min())}


def run_iteration(
    starts: list[Start],
    settings: Settings,
    constraint_fn: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    evaluate_fn: Callable[[np.ndarray], list[Evaluation]],
) -> tuple[list[Start], list[dict | None]]:
    """One iteration of every running start, their trial points batched.

    ``constraint_fn(X) -> (C, J)`` and ``evaluate_fn(X)`` take a stack ``X`` of shape
    ``(N, n)``, one row per start; a start that waits for the others, or whose trial violates
    a constraint, is given its current point instead, so that every point rolled out is
    feasible. Rows must be independent of each other.
    """
    gens = {i: iterate(st, settings) for i, st in enumerate(starts) if st.reason is None}
    out = list(starts)
    rows: list[dict | None] = [None] * len(starts)
    pending = {}
    for i, gen in gens.items():
        try:
            pending[i] = next(gen)
        except StopIteration as stop:
            out[i], rows[i] = stop.value
    while pending:
        X = np.stack([pending.get(i, st.x) for i, st in enumerate(out)])
        C, Jc = (np.asarray(a, float) for a in constraint_fn(X))
        feasible = np.array([i in pending and bool(np.all(C[i] > 0.0)) for i in range(len(out))])
        evs: list[Evaluation | None] = [None] * len(out)
        if feasible.any():
            Xe = np.where(feasible[:, None], X, np.stack([st.x for st in out]))
            rolled = evaluate_fn(Xe)
            evs = [rolled[i] if feasible[i] else None for i in range(len(out))]
        nxt = {}
        for i in pending:
            try:
                nxt[i] = gens[i].send(Trial(C[i], Jc[i], evs[i]))
            except StopIteration as stop:
                out[i], rows[i] = stop.value
        pending = nxt
    return out, rows


class State(NamedTuple):
    """The driver's state of an L-BFGS run, at an iteration boundary: every start, the rollouts
    spent, the starts' initial costs and each start's newest history row (``None`` before its
    first iteration)."""

    starts: list[Start]
    rollouts: int
    initial: list[float]
    last: list[dict | None]


class Tuner:
    """L-BFGS as a :class:`tuning.driver.Method`: one :func:`run_iteration` of every start a step.

    ``constraint_fn`` and ``evaluate_fn`` are those of :func:`run_iteration`; ``points()`` the
    stack of starting points (called by ``init``, after ``compile``); ``unravel(x)`` the
    variables of a point; ``batch`` the rollouts of one evaluation of one point; ``compile()``
    compiles the programs behind the functions.
    The history row of an iteration is the best start's (every method's rows hold its cost and
    gradient norm), with every start's cost and reason.
    """

    name = "lbfgs"

    @staticmethod
    def _best(starts) -> int:
        return _best(starts)

    def __init__(
        self, settings: Settings, *, constraint_fn, evaluate_fn, points, unravel, batch: int,
        compile=None,
    ):  # fmt: skip
        self.settings, self.batch, self._unravel = settings, batch, unravel
        self.total = settings.iterations
        self._constraints, self._evaluate = constraint_fn, evaluate_fn
        self._points, self._compile = points, compile

    def compile(self) -> None:
        if self._compile is not None:
            self._compile()

    def init(self) -> State:
        from tuning.driver import InfeasibleStart

        X0 = np.asarray(self._points())
        n = X0.shape[0]
        C, Jc = (np.asarray(a) for a in self._constraints(X0))
        evs = self._evaluate(X0)
        starts = [new_start(X0[i], evs[i], C[i], Jc[i], self.settings) for i in range(n)]
        bad = [i for i, ev in enumerate(evs) if not ev.finite]
        if bad:
            raise InfeasibleStart(f"the cost or its gradient is not finite at start {bad[0]}")
        return State(starts, n * self.batch, [st.f for st in starts], [None] * n)

    def done(self, state) -> str | None:
        if any(st.reason is None for st in state.starts):
            return None
        return state.starts[self._best(state.starts)].reason

    def step(self, state: State):
        from tuning.driver import Step

        n = len(state.starts)
        calls = [0]

        def evaluate(X):
            calls[0] += 1
            return self._evaluate(X)

        starts, rows = run_iteration(state.starts, self.settings, self._constraints, evaluate)
        rollouts = state.rollouts + calls[0] * n * self.batch
        last = [r if r is not None else old for r, old in zip(rows, state.last, strict=True)]
        best = self._best(starts)
        done = max(st.iteration for st in starts)
        row = {
            **last[best], "iteration": done, "start": best, "costs": [st.f for st in starts],
            "reasons": [st.reason for st in starts], "rollouts": rollouts,
        }  # fmt: skip
        text = f"cost {row['cost']:.4g} |grad| {row['grad_norm']:.3g}"
        return State(starts, rollouts, state.initial, last), Step(row, done, done, text)

    def _summary(self, state) -> tuple[int, dict]:
        """The best start and the run's summary, from starts that hold ``iteration``,
        ``evaluations``, ``infeasible``, ``reason`` and ``f`` (this method's and
        :mod:`tuning.epigraph`'s)."""
        starts = state.starts
        best = self._best(starts)
        return best, {
            "method": self.name,
            "iterations": max((st.iteration for st in starts), default=0),
            "evaluations": sum(st.evaluations for st in starts),
            "infeasible_trials": sum(st.infeasible for st in starts),
            "rollouts": state.rollouts,
            "starts": len(starts),
            "best_start": best,
            "reason": starts[best].reason,
            "reasons": [st.reason for st in starts],
            "initial_cost": state.initial[0],
            "initial_costs": state.initial,
            "final_cost": starts[best].f,
            "final_costs": [st.f for st in starts],
        }

    def result(self, state: State):
        starts = state.starts
        best, summary = self._summary(state)
        if starts[best].outside_goals:  # its f is the goals' violation, not the cost
            summary["final_cost"] = None
            summary["final_violation"] = starts[best].f
        return self._unravel(starts[best].x), summary

    def save(self, state: State):
        arrays = {}
        for i, st in enumerate(state.starts):
            for k, v in st._asdict().items():
                if k != "reason":
                    arrays[f"s{i}_{k}"] = np.asarray(v)
        meta = {"reasons": [st.reason for st in state.starts], "rollouts": state.rollouts,
                "initial": state.initial, "last": state.last}  # fmt: skip
        return arrays, meta

    def load(self, arrays, meta) -> State:
        starts = []
        for i, reason in enumerate(meta["reasons"]):
            fields = {}
            for k in Start._fields:
                if k == "reason":
                    fields[k] = reason
                    continue
                name = f"s{i}_{k}"
                if k in ("gc", "gJ", "fmask") and name not in arrays:  # an older checkpoint
                    continue
                v = arrays[name]
                fields[k] = v.item() if v.ndim == 0 else np.array(v)
            starts.append(Start(**fields))
        return State(starts, int(meta["rollouts"]), list(meta["initial"]), list(meta["last"]))


def _best(starts: list[Start]) -> int:
    """The start with the lowest cost (the first of equals); with goals, one that meets them
    before any that does not (whose ``f`` is its violation)."""
    return min(range(len(starts)), key=lambda i: (starts[i].outside_goals, starts[i].f))


# ----------------------------------------------------------------------------- the method spec


def programs(problem, x0, unravel, starts: int):
    """The two programs of this method for a stack of ``starts`` points of the problem's
    training batch, through the program cache (:mod:`tuning.programs`):
    ``constraints(X) -> (C, J)`` and ``evaluate(X) -> (cost, grad, diverged, rms_error)`` (with
    goals also the goals' constraints and their Jacobian); and a stack ``X`` of zeros of the
    right shape. ``dobjax bench`` times the compile of ``evaluate``, the tuning step of the
    default method."""
    import jax
    import jax.numpy as jnp

    from tuning import programs as progs

    train = problem.training

    def con(x):
        return problem.constraints(unravel(x))

    def loss(x):
        return problem.batch_loss(unravel(x), train)

    @jax.jit
    def constraints(X):
        return jax.vmap(lambda x: (con(x), jax.jacfwd(con)(x)))(X)

    @jax.jit
    def evaluate(X):
        (cost, info), g = jax.vmap(jax.value_and_grad(loss, has_aux=True))(X)
        return cost, g, info.diverged, info.rms_error

    if problem.goal_loss is not None:

        def both(x):
            cost, info, c = problem.goal_rows(unravel(x), train)
            return jnp.concatenate([cost[None], c]), info

        def tail(x):
            return problem.tail_rows(unravel(x))

        @jax.jit
        def evaluate(X):  # with goals: the goals' constraints and their Jacobian
            """One forward rollout per point and a reverse pass per row of ``[cost, c]``; with
            a goal batch, one more rollout of its tail and a reverse pass per chance goal's
            row."""

            def one(x):
                out, vjp, info = jax.vjp(both, x, has_aux=True)
                rows = jax.vmap(lambda e: vjp(e)[0])(jnp.eye(out.size, dtype=out.dtype))
                c, J = out[1:], rows[1:]
                if problem.on_tail():
                    ct, vjp_t = jax.vjp(tail, x)
                    Jt = jax.vmap(lambda e: vjp_t(e)[0])(jnp.eye(ct.size, dtype=ct.dtype))
                    c, J = problem.assemble(c, ct), problem.assemble(J, Jt)
                return out[0], rows[0], info, c, J

            cost, g, info, c, J = jax.vmap(one)(X)
            return cost, g, info.diverged, info.rms_error, c, J

    X = jnp.zeros((starts, x0.size), x0.dtype)
    key = {**problem.program_key(), "starts": starts}
    constraints = progs.cached_jit(constraints, (X,), key={"program": "lbfgs_constraints", **key})
    evaluate = progs.cached_jit(
        evaluate, (X,), key={"program": "lbfgs_evaluate", **key},
        compiler_options=progs.quick_compile_options(),
    )  # fmt: skip
    return constraints, evaluate, X


def start_points(x0, cfg, constraints_fn) -> np.ndarray:
    """``lbfgs.starts`` feasible starting points: ``x0``, then seeded perturbations of it by
    ``start_spread`` standard deviations in the unconstrained variables (halved until
    feasible)."""
    import jax.numpy as jnp

    q = cfg.lbfgs
    n = q.starts
    X = np.tile(np.asarray(x0), (n, 1))
    rng = np.random.default_rng([cfg.seed, 0x5EED])
    for i in range(1, n):
        spread = q.start_spread
        for _ in range(30):
            trial = np.asarray(x0) + spread * rng.standard_normal(x0.size)
            X[i] = trial
            C, _ = constraints_fn(jnp.asarray(X))
            if np.all(np.asarray(C)[i] > 0):
                break
            spread *= 0.5
        else:
            X[i] = np.asarray(x0)
    return X


def _evaluations(raw) -> list:
    cost, g, diverged, rms, *goal = (np.asarray(a) for a in raw)
    if goal:  # the goals' constraints and their Jacobian
        gc, gJ = goal
        return [
            Evaluation(float(cost[i]), g[i], int(diverged[i]), rms[i], gc[i], gJ[i])
            for i in range(cost.shape[0])
        ]
    return [
        Evaluation(float(cost[i]), g[i], int(diverged[i]), rms[i]) for i in range(cost.shape[0])
    ]


def make(problem, z0, starts=None) -> Tuner:
    """L-BFGS on the problem's training batch from the variables ``z0`` (and, as one batch with
    it, from the flat points ``starts``, ``(S, n)``, if given)."""
    import jax
    import jax.numpy as jnp
    from jax.flatten_util import ravel_pytree

    cfg = problem.cfg
    x0, unravel = ravel_pytree(z0)
    more = np.zeros((0, x0.size)) if starts is None else np.asarray(starts, float)
    constraints, evaluate, X = programs(problem, x0, unravel, cfg.lbfgs.starts + len(more))

    def compile_programs():
        constraints.compile(X)
        evaluate.compile(X)

    def points():
        X0 = start_points(x0, cfg, lambda Xs: constraints(jnp.pad(Xs, ((0, len(more)), (0, 0)))))
        return np.concatenate([X0, more]) if len(more) else X0

    settings = Settings.from_config(cfg.lbfgs)
    if problem.goals and cfg.lbfgs.feasibility_axes:
        settings = settings._replace(variable_axes=tuple(problem.variable_axes(z0)),
                                     row_axes=problem.goal_row_axes())  # fmt: skip
    return Tuner(
        settings, constraint_fn=lambda Xs: constraints(jnp.asarray(Xs)),
        evaluate_fn=lambda Xs: _evaluations(evaluate(jnp.asarray(Xs))),
        points=points,
        unravel=lambda x: jax.tree.map(np.asarray, unravel(jnp.asarray(x))),
        batch=cfg.training.batch, compile=compile_programs,
    )  # fmt: skip


def _check(cfg) -> str | None:
    if cfg.objective.aggregate == "max":
        return (
            'objective.aggregate "max" is minimised by optimizer.method "epigraph" (L-BFGS on '
            "the worst case is not differentiable where two scenarios share it)"
        )
    return None


SPEC = Spec(
    "lbfgs", "L-BFGS on the gradient through the rollout (the default)", make,
    budget=("lbfgs", "iterations"), section="lbfgs", settings=LbfgsConfig,
    section_doc="L-BFGS, the default method",
    parallel=lambda cfg: (_points(cfg), f", {_points(cfg)} starts"), check=_check, starts=True,
)  # fmt: skip


def _points(cfg) -> int:
    """The points of one evaluation: the perturbed starts of ``lbfgs.starts`` and the job's
    ``training.starts`` beside them."""
    return cfg.lbfgs.starts + cfg.training.starts - 1
