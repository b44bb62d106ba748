"""The worst case searched for: ``dobjax evaluate --worst-case K``.

``dobjax evaluate`` reports the worst of the scenarios it sampled. This module searches the
distribution's box for a worse one. For each gain set it starts from the ``K`` evaluated
scenarios of largest per-scenario cost ``J`` (the objective's,
:func:`tuning.objective.scenario_cost` with the config's weights; a diverged scenario costs
the objective's ``divergence_penalty`` and ranks above every other, the earliest divergence
first) and climbs ``J`` by projected gradient ascent over the box in unit coordinates
(:class:`dobjax.sampling.Unit`: plant parameters, disturbance bias, amplitude and frequency
scales, phases, initial offsets, each in [0, 1]; :func:`dobjax.sampling.scenario_at`). The
gradient is reverse mode through :func:`dobjax.simulate` (float64), all ``K`` starts of all
gain sets in one ``jax.vmap``.

The step (:data:`STEPS` of them, :data:`STEP_SIZE` in unit coordinates) is optax's Adam on the
gradient normalised by its largest component (so the step does not depend on the cost's scale, which
is 1e-7 m^2 for tuned gains and 1e-1 for the paper's), followed by clipping to [0, 1]; a fixed
range has no freedom (its gradient is masked). The best point seen is kept. A step at which the
loop diverges ends that ascent: the diverged scenario is the worst found (it costs the penalty
and is reported as diverged with its time, never averaged with the others). A step whose
gradient is not finite ends the ascent too. Measurement noise, if the config has any, is the
start scenario's own draw, held fixed (common random numbers), so ``J`` is a deterministic
function of the scenario.

:func:`search` returns the document of ``worst_case.json``: per gain set ``sampled_worst`` and
``found``, each with ``cost`` and ``scenario`` (:func:`scenario_entry`: every parameter as plain
floats, full precision; :func:`scenario_from_entry` rebuilds it exactly), and for ``found``
``inside`` (:func:`dobjax.sampling.inside`), the ``history`` of the ascent that found it (its
cost at every step) and ``ratio`` (found over sampled cost). :func:`write` writes the file and
``fig_worst_case.png``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from dobjax import sampling
from dobjax.metrics import from_summary
from dobjax.scenario import (
    Disturbance,
    DisturbanceSum,
    MeasurementNoise,
    Piecewise,
    Ramps,
    Reference,
    Scenario,
    Steps,
    Trace,
)
from dobjax.simulation import Checkpoint, SaveSummary
from tuning import io, plants, plots
from tuning.checkpointing import checkpoint_policy
from tuning.objective import scenario_cost
from tuning.problem import OUTCOME_RECORD, Problem

FORMAT = "dobjax-worst-case/1"
#: Steps of the ascent from each start (each one gradient of one rollout per start).
STEPS = 30
#: Adam's step size in unit coordinates (the box is [0, 1] along every free coordinate).
STEP_SIZE = 0.05
#: Adam's moment decays and its denominator's guard (on the normalised gradient).
BETA1, BETA2, EPS = 0.9, 0.999, 1e-8
#: The files :func:`write` writes.
OUTPUT_NAMES = ("worst_case.json", "fig_worst_case.png")


def _summary(problem: Problem, gains, scenario, noise, adjoint=None):
    return problem.rollout(gains, scenario, noise, record=SaveSummary(), adjoint=adjoint)


def _forward(problem: Problem):
    """``(gains, scenario, noise) -> (J, diverged, diverged_at)``, batched and jitted; ``J`` is
    the penalty where the rollout diverged."""

    def one(gains, scenario, noise):
        s = _summary(problem, gains, scenario, noise)
        J = scenario_cost(s, *problem.weights)
        return jnp.where(s.diverged, problem.penalty, J), s.diverged, s.diverged_at

    return jax.jit(jax.vmap(one))


def costs_of(problem: Problem, gains: list, scenarios: list, noises: list) -> list[tuple]:
    """``(J, diverged, diverged_at)`` of each scenario (with its gains and measurement noise,
    or None), simulated as the ascent simulates; ``J`` is the divergence penalty for a diverged
    scenario."""
    nz = None if noises[0] is None else _stack(noises)
    J, div, at = _forward(problem)(_stack(gains), _stack(scenarios), nz)
    return [(float(j), bool(d), float(a)) for j, d, a in zip(J, div, at, strict=True)]


def cost_of(problem: Problem, gains, scenario: Scenario, noise=None) -> tuple[float, bool, float]:
    """:func:`costs_of` of one scenario."""
    return costs_of(problem, [gains], [scenario], [noise])[0]


def _value_and_grad(problem: Problem, batch: int, goal=None):
    """``(gains, u, noise) -> ((J, (diverged, diverged_at)), dJ/du)``, batched and jitted; with
    ``goal = (metric, j, bound)`` the value climbed is that metric's entry ``j`` over
    ``bound`` (a goal's normalised value, :func:`tuning.robust.goal_worst_cases`) in place of
    ``J``."""
    r = problem.rollout
    adjoint = Checkpoint.of(checkpoint_policy(problem.cfg.simulation.checkpoint, batch,
                                              r.horizon, r.dt))  # fmt: skip

    def J(gains, u, noise):
        s = _summary(problem, gains, sampling.scenario_at(problem.dist, u), noise, adjoint)
        return scenario_cost(s, *problem.weights), (s.diverged, s.diverged_at)

    def V(gains, u, noise):
        metric, j, bound = goal
        out = problem.rollout(gains, sampling.scenario_at(problem.dist, u), noise,
                              record=OUTCOME_RECORD, adjoint=adjoint)  # fmt: skip
        s = out["summary"]
        value = getattr(from_summary(s, out["inputs"]), metric)[j] / bound
        return value, (s.diverged, s.diverged_at)

    f = J if goal is None else V
    return jax.jit(jax.vmap(jax.value_and_grad(f, argnums=1, has_aux=True)))


class Ascent(NamedTuple):
    """One ascent: the best point seen and how it got there."""

    u: sampling.Unit  # the best point (one, no batch axis)
    cost: float  # its J (the penalty if it diverged)
    history: list[float]  # J at the start and after every step (the penalty where it diverged)
    diverged: bool
    diverged_at: float  # +inf if it did not diverge
    steps: int  # steps taken (fewer than STEPS if it diverged or its gradient was not finite)
    stopped: str  # why it ended: "budget", "diverged", "non-finite gradient"


def _where_active(active: np.ndarray, new, old):
    """Per start (the leading axis), ``new`` where ``active``, else ``old``."""
    on = jnp.asarray(active)
    return jax.tree.map(lambda a, b: jnp.where(on.reshape((-1,) + (1,) * (a.ndim - 1)), a, b),
                        new, old)  # fmt: skip


def _stack(trees):
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


def ascend(
    problem: Problem, gains: list, starts: list, noises: list | None = None, *,
    steps: int | None = None, step_size: float | None = None, progress=None, goal=None,
) -> list[Ascent]:  # fmt: skip
    """Projected gradient ascent of ``J`` from every start at once (the module docstring).

    ``gains``, ``starts`` (:class:`~dobjax.sampling.Unit` points) and ``noises``
    (:class:`~dobjax.scenario.MeasurementNoise` each, or None for none) are per start.
    ``progress(done, total)`` is called after every step. ``steps`` and ``step_size`` default
    to :data:`STEPS` and :data:`STEP_SIZE` (read at the call). ``goal = (metric, j, bound)``
    climbs a goal's normalised value in place of ``J`` (:func:`_value_and_grad`; the
    ``cost`` of each :class:`Ascent` is then that value).
    """
    steps = STEPS if steps is None else steps
    step_size = STEP_SIZE if step_size is None else step_size
    if steps < 0 or not step_size > 0:
        raise ValueError(f"need steps >= 0 and step_size > 0, got {steps}, {step_size}")
    B = len(starts)
    if B == 0:
        return []
    vg = _value_and_grad(problem, B, goal)
    g_batch = _stack(gains)
    nz_batch = None if noises is None or noises[0] is None else _stack(noises)
    _, unravel = ravel_pytree(starts[0])
    free = np.asarray(
        ravel_pytree(jax.tree.map(lambda m: jnp.asarray(m, float), sampling.free(problem.dist)))[0]
    )
    flat = np.stack([np.asarray(ravel_pytree(s)[0]) for s in starts])  # (B, D)
    to_tree = jax.vmap(unravel)

    def evaluate(x):
        (J, (div, at)), grad = vg(g_batch, to_tree(jnp.asarray(x)), nz_batch)
        grad = np.asarray(jax.vmap(lambda t: ravel_pytree(t)[0])(grad))
        return np.asarray(J), np.asarray(div), np.asarray(at), grad * free

    J, div, at, grad = evaluate(flat)
    cost = np.where(div, problem.penalty, J)
    history = [[float(c)] for c in cost]
    best, best_cost = flat.copy(), cost.copy()
    best_div, best_at = div.copy(), np.where(div, at, np.inf)
    taken = np.zeros(B, int)
    stopped = np.array(["diverged" if d else "budget" for d in div], dtype=object)
    active = ~div
    bad = active & ~np.all(np.isfinite(grad), axis=1)
    stopped[bad], active = "non-finite gradient", active & ~bad
    adam = optax.adam(step_size, b1=BETA1, b2=BETA2, eps=EPS)
    opt_state, x = jax.vmap(adam.init)(jnp.asarray(flat)), flat.copy()
    for t in range(1, steps + 1):
        if not active.any():
            break
        scale = np.max(np.abs(grad), axis=1, keepdims=True)
        gn = np.where(scale > 0, grad / np.where(scale > 0, scale, 1.0), 0.0)
        # ascent: optax descends, so it is handed the negated gradient; a start that has ended
        # keeps its state
        updates, new_state = jax.vmap(adam.update)(jnp.asarray(-gn), opt_state)
        opt_state = _where_active(active, new_state, opt_state)
        x = np.where(active[:, None], np.clip(x + np.asarray(updates), 0.0, 1.0), x)
        J, div, at, grad = evaluate(x)
        for b in np.flatnonzero(active):
            taken[b] = t
            c = problem.penalty if div[b] else float(J[b])
            history[b].append(c)
            if div[b]:  # the worst there is: it ends the ascent
                best[b], best_cost[b], best_div[b], best_at[b] = x[b], c, True, at[b]
                stopped[b], active[b] = "diverged", False
                continue
            if c > best_cost[b]:
                best[b], best_cost[b] = x[b], c
            if not np.all(np.isfinite(grad[b])):
                stopped[b], active[b] = "non-finite gradient", False
        if progress is not None:
            progress(t, steps)
    return [
        Ascent(unravel(jnp.asarray(best[b])), float(best_cost[b]), history[b], bool(best_div[b]),
               float(best_at[b]), int(taken[b]), str(stopped[b]))
        for b in range(B)
    ]  # fmt: skip


# ------------------------------------------------------------------ scenarios as plain JSON


def _floats(a):
    """An array as plain floats and lists (a 0-d array as one float), full precision."""
    return np.asarray(a, dtype=np.float64).tolist()


#: The disturbance terms of a :class:`~dobjax.scenario.DisturbanceSum` by the kind an entry
#: names, and their fields.
_TERMS = {"steps": Steps, "ramps": Ramps, "trace": Trace}


def _reference_entry(r) -> dict[str, Any]:
    if isinstance(r, Piecewise):  # waypoints or samples: its knots and coefficients exactly
        return {"kind": "piecewise", "times": _floats(r.times), "coeffs": _floats(r.coeffs)}
    if isinstance(r, Reference):
        return {f: _floats(getattr(r, f)) for f in Reference._fields}
    raise ValueError(f"the worst-case search has no entry for a reference {type(r).__name__}")


def _disturbance_entry(d) -> dict[str, Any]:
    out = {f: _floats(getattr(d, f)) for f in Disturbance._fields}  # a sum's are its base's
    if isinstance(d, DisturbanceSum):
        kinds = {cls: kind for kind, cls in _TERMS.items()}
        out["terms"] = [
            {"kind": kinds[type(t)], **{f: _floats(getattr(t, f)) for f in type(t)._fields}}
            for t in d.terms
        ]
    elif not isinstance(d, Disturbance):
        raise ValueError(f"the worst-case search has no entry for a disturbance {type(d).__name__}")
    return out


def scenario_entry(scenario: Scenario, noise: MeasurementNoise | None = None) -> dict[str, Any]:
    """Every parameter of one scenario (and its measurement noise, or None) as plain floats and
    lists at full precision (Python's shortest round-tripping repr): enough to rebuild it
    exactly (:func:`scenario_from_entry`). A sinusoid reference is its four fields; a
    piecewise one (waypoints, samples) is ``{"kind": "piecewise", "times", "coeffs"}``; the
    disturbance is its (base's) four fields, with ``"terms"`` (each with its ``"kind"``:
    steps, ramps, trace) where the task adds any."""
    return {
        "params": {f: _floats(getattr(scenario.params, f)) for f in type(scenario.params)._fields},
        "reference": _reference_entry(scenario.reference),
        "disturbance": _disturbance_entry(scenario.disturbance),
        "initial_offset": _floats(scenario.initial_offset),
        "noise": None if noise is None else {
            "std": _floats(noise.std), "key": np.asarray(noise.key).astype(np.uint32).tolist()
        },
    }  # fmt: skip


def scenario_from_entry(
    entry: dict, plant: str = "arm"
) -> tuple[Scenario, MeasurementNoise | None]:
    """The scenario (and its measurement noise, or None) of a :func:`scenario_entry`, e.g. a
    ``scenario`` of ``worst_case.json``, on the plant of that name (or a config's
    ``{"urdf": path}``)."""
    ptype = type(plants.get(plant).nominal)

    def arr(v):
        return jnp.asarray(np.asarray(v, dtype=np.float64))

    r, d = entry["reference"], entry["disturbance"]
    if r.get("kind") == "piecewise":
        reference = Piecewise(arr(r["times"]), arr(r["coeffs"]))
    else:
        reference = Reference(**{f: arr(r[f]) for f in Reference._fields})
    disturbance = Disturbance(**{f: arr(d[f]) for f in Disturbance._fields})
    if "terms" in d:
        terms = tuple(
            _TERMS[t["kind"]](**{f: arr(t[f]) for f in _TERMS[t["kind"]]._fields})
            for t in d["terms"]
        )
        disturbance = DisturbanceSum(disturbance, terms)
    sc = Scenario(
        ptype(**{f: arr(entry["params"][f]) for f in ptype._fields}),
        reference,
        disturbance,
        arr(entry["initial_offset"]),
    )
    nz = entry.get("noise")
    noise = None
    if nz is not None:
        noise = MeasurementNoise(arr(nz["std"]), jnp.asarray(np.asarray(nz["key"], np.uint32)))
    return sc, noise


def unit_entry(u: sampling.Unit) -> dict[str, Any]:
    """A :class:`~dobjax.sampling.Unit` point as plain floats and lists."""
    return {
        "params": {f: float(getattr(u.params, f)) for f in type(u.params)._fields},
        **{f: np.asarray(getattr(u, f), np.float64).tolist() for f in sampling.Unit._fields[1:]},
    }


# ------------------------------------------------------------------ the search of evaluate


def starts_of(cost: np.ndarray, diverged: np.ndarray, diverged_at: np.ndarray, penalty: float,
              k: int) -> list[int]:  # fmt: skip
    """The ``k`` scenarios of largest objective cost: diverged first (they cost the penalty),
    the earliest divergence first, then by ``J``, largest first (ties: the lower index)."""
    J = np.where(diverged, np.inf, cost)
    at = np.where(diverged, diverged_at, np.inf)
    order = np.lexsort((np.arange(J.size), at, -J))
    return [int(i) for i in order[:k]]


def _noise(noise) -> MeasurementNoise | None:
    return None if noise is None else MeasurementNoise(*noise)


def search(
    cfg, engine, sets, res, k: int, *, steps: int | None = None,
    step_size: float | None = None, progress=None,
) -> tuple[dict[str, Any], list]:  # fmt: skip
    """The worst-case search of ``dobjax evaluate --worst-case k`` over the evaluation ``res``
    (:class:`tuning.evaluate.engine.Results`, with its per-scenario ``cost``) of ``sets``.

    Returns ``(document, figure rows)``: the document of ``worst_case.json`` (module docstring)
    and, per gain set, what :func:`write` draws. ``steps`` and ``step_size``: as :func:`ascend`.
    """
    steps = STEPS if steps is None else steps
    step_size = STEP_SIZE if step_size is None else step_size
    n = int(res.diverged[0].size)
    if not (isinstance(k, int) and 1 <= k <= n):
        raise ValueError(f"--worst-case must be between 1 and the {n} scenarios evaluated, got {k}")
    if res.cost is None:
        raise ValueError("the evaluation has no per-scenario cost")
    t0 = time.perf_counter()
    problem = engine.problem
    jobs = []  # (gain set, start index, scenario, noise)
    for g in range(len(sets)):
        for i in starts_of(res.cost[g], res.diverged[g], res.diverged_at[g], problem.penalty, k):
            sc, nz = engine.scenario(i)
            jobs.append((g, i, sc, _noise(nz)))
    asc = ascend(
        problem, [sets[g].gains for g, *_ in jobs],
        [sampling.unit_of(problem.dist, sc) for _, _, sc, _ in jobs],
        [nz for *_, nz in jobs], steps=steps, step_size=step_size, progress=progress,
    )  # fmt: skip
    best = []  # per gain set: its ascents, the first start (the sampled worst), the worst found
    for g in range(len(sets)):
        mine = [(j, a) for j, a in zip(jobs, asc, strict=True) if j[0] == g]
        # the worst ascent: a divergence (the earliest) above any cost
        key = [(a.diverged, -a.diverged_at if a.diverged else a.cost) for _, a in mine]
        pick = mine[max(range(len(mine)), key=key.__getitem__)]
        sc = jax.tree.map(np.asarray, sampling.scenario_at(problem.dist, pick[1].u))
        best.append((mine, pick, sc))
    rechecked = costs_of(  # the found scenarios re-simulated from themselves, as a file would
        problem, [s.gains for s in sets], [sc for *_, sc in best],
        [pick[0][3] for _, pick, _ in best],
    )  # fmt: skip
    doc_sets, rows = {}, []
    for g, s in enumerate(sets):
        mine, ((_, i_best, _, nz_best), a), sc_best = best[g]
        (_, i0, sc0, nz0), _ = mine[0]
        sampled = {
            "index": i0,
            "cost": problem.penalty if res.diverged[g][i0] else float(res.cost[g][i0]),
            "diverged": bool(res.diverged[g][i0]),
            "diverged_at": float(res.diverged_at[g][i0]) if res.diverged[g][i0] else None,
            "scenario": scenario_entry(sc0, nz0),
        }
        cost, div, at = rechecked[g]
        found = {
            "start_index": i_best,
            "cost": cost,
            "diverged": div,
            "diverged_at": at if div else None,
            "inside": bool(sampling.inside(problem.dist, sc_best)),
            "ratio": cost / sampled["cost"] if sampled["cost"] > 0 else None,
            "steps": a.steps,
            "stopped": a.stopped,
            "history": a.history,
            "unit": unit_entry(a.u),
            "scenario": scenario_entry(sc_best, nz_best),
        }
        doc_sets[s.label] = {
            "sampled_worst": sampled,
            "found": found,
            "starts": [
                {"index": j[1], "start_cost": a.history[0], "cost": a.cost, "diverged": a.diverged,
                 "steps": a.steps, "stopped": a.stopped}
                for j, a in mine
            ],
        }  # fmt: skip
        rows.append((s.label, s.gains, (sc0, nz0), (sc_best, nz_best), sampled, found))
    doc = {
        "format": FORMAT,
        "controller": cfg.controller,
        "plant": cfg.plant,
        "horizon": problem.rollout.horizon,
        "dt": problem.rollout.dt,
        "scenarios": n,
        "seed": int(cfg.evaluation.seed),
        "worst_case": k,
        "measurement_noise": engine.noise is not None,
        "cost": {
            "error_weights": list(problem.weights[0]),
            "control_weight": problem.weights[1],
            "smoothness_weight": problem.weights[2],
            "divergence_penalty": problem.penalty,
        },
        "method": {"steps": steps, "step_size": step_size, "beta1": BETA1, "beta2": BETA2,
                   "eps": EPS,
                   "step": "optax's adam on the max-normalised gradient, clipped to [0, 1]"},
        "axes": plants.get(cfg.plant).axis_labels,
        "gain_sets": doc_sets,
        "wall_s": time.perf_counter() - t0,
    }  # fmt: skip
    return doc, rows


def _trajectories(problem: Problem, rows):
    f = problem.trajectory
    return [
        (label, jax.tree.map(np.asarray, f(g, *a)), jax.tree.map(np.asarray, f(g, *b)), s, fo)
        for label, g, a, b, s, fo in rows
    ]


def figure(path: Path, problem: Problem, rows, axes) -> Path:
    """``fig_worst_case.png``: per gain set (a row) and axis (a column), the tracking error of
    the found worst case against the sampled worst, each up to its divergence."""
    import matplotlib.pyplot as plt

    trajs = _trajectories(problem, rows)
    n = len(axes)
    fig, axs = plt.subplots(len(trajs), n, figsize=(5.5 * n, 2.8 * len(trajs)), sharex=True,
                            squeeze=False)  # fmt: skip
    for r, (label, ts, tf, s, fo) in enumerate(trajs):
        for tr, what, c, style in (
            (ts, f"sampled worst (scenario {s['index']}), J = {s['cost']:.4g}", "0.45", "--"),
            (tf, f"found, J = {fo['cost']:.4g}", plots._color(r + 1), "-"),
        ):
            keep = tr.t <= float(tr.diverged_at)
            lab = what + (f" (diverged at {float(tr.diverged_at):.3g} s)" if tr.diverged else "")
            for a in range(n):
                e = tr.x[keep, 2 * a] - tr.reference.q[keep, a]
                axs[r, a].plot(tr.t[keep], e, color=c, ls=style, lw=1.0, label=lab)
        for a in range(n):
            axs[r, a].set_ylabel(f"{label}: error {axes[a]}" if a == 0 else f"error {axes[a]}",
                                 fontsize=8)  # fmt: skip
            axs[r, a].grid(alpha=0.3)
        plots._legend(axs[r, 0], fontsize=7)
    for a in range(n):
        axs[-1, a].set_xlabel("t [s]")
    fig.suptitle("Worst case found by gradient ascent over the box, against the sampled worst",
                 fontsize=10)  # fmt: skip
    return plots._save(fig, path)


def write(out: Path, doc: dict, rows, problem: Problem, *, plot: bool = True) -> list[Path]:
    """Writes ``worst_case.json`` (strict JSON, atomically) and, if ``plot``,
    ``fig_worst_case.png`` into ``out``; returns their paths."""
    out = Path(out)
    paths = []
    if plot:
        paths.append(figure(out / "fig_worst_case.png", problem, rows, doc["axes"]))
    text = io.dumps_strict(doc, indent=2) + "\n"
    paths.append(io.write_text_atomic(out / "worst_case.json", text))
    return paths
