"""The check that admits a baseline: its closed-loop states against dobjax's, at every step.

A baseline whose trajectory is further from ``dobjax.simulation.rollout`` than
:data:`AGREEMENT_TOL` (scaled per state component, :func:`tuning.bench.baselines.agreement`)
raises :class:`BaselineMismatchError`, and its timing is not reported.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import numpy as np

from dobjax.simulation import ClosedLoop, simulate
from tuning.bench import baselines as bl
from tuning.bench.cases import DT, dob_setup, make_batch

AGREEMENT_TOL = 1e-8  # largest scaled state difference a baseline may have against dobjax


class BaselineMismatchError(RuntimeError):
    """A baseline's trajectory does not agree with dobjax's: its timing is not reported."""


@functools.lru_cache(maxsize=4)
def reference(batch: int, horizon: float, dt: float):
    """:func:`reference_trajectory` of ``make_batch(batch)``, computed once per size."""
    return reference_trajectory(make_batch(batch), horizon, dt)


def reference_trajectory(scenarios, horizon: float, dt: float = DT):
    """dobjax's sampled trajectory of a batch: plant states (4, N+1, B) and estimates (2, N+1, B),
    the layout of :mod:`tuning.bench.baselines`."""
    controller, gains, _ = dob_setup()
    loop = ClosedLoop(controller)
    run = jax.jit(jax.vmap(lambda s: simulate(loop, gains, s, horizon=horizon, dt=dt)))
    tr = run(scenarios)
    x = np.transpose(np.asarray(tr.x), (2, 1, 0))
    est = np.transpose(np.asarray(tr.estimate), (2, 1, 0))
    return x, est


def check_agreement(name: str, y, data, x_ref, est_ref, *, horizon: float) -> dict[str, Any]:
    """Compares a baseline's closed-loop states ``y`` (10, N+1, B) with dobjax's; raises
    :class:`BaselineMismatchError` above :data:`AGREEMENT_TOL`."""
    state = bl.agreement(np.asarray(y)[:4], x_ref)
    est = bl.agreement(bl.estimate(data, np.asarray(y)), est_ref)
    result = {
        "max_scaled_state_diff": state,
        "max_scaled_estimate_diff": est,
        "horizon_s": horizon,
        "scenarios": int(x_ref.shape[-1]),
        "tolerance": AGREEMENT_TOL,
    }
    if not (state <= AGREEMENT_TOL and est <= AGREEMENT_TOL):
        raise BaselineMismatchError(
            f"{name} baseline disagrees with dobjax: scaled state difference {state:.3g}, "
            f"estimate difference {est:.3g} (tolerance {AGREEMENT_TOL:g}); timing not reported"
        )
    return result
