"""The reverse-mode policy of the tuner's rollouts and the memory its carries take.

A module of its own, importing nothing of the tuner, so that the size checks of
:mod:`tuning.limits` (which the config runs) and :mod:`tuning.objective` share it without an
import cycle.
"""

from __future__ import annotations

from dobjax import simulation

#: Bytes per scenario and step that the ``"steps"`` policy keeps for the gradient: a bound on
#: XLA's estimate, 210 B for the DOB (tests/test_objective.py measures it).
STEP_CARRY_BYTES = 256
#: The same for the ``"blocks"`` policy, per scenario and block of ``simulation.BLOCK_STEPS``
#: steps (a bound on 277 to 290 B, with the residuals of the block being differentiated).
BLOCK_CARRY_BYTES = 320
#: Memory the ``"auto"`` policy lets the carries take before it nests sqrt(n) segments: 8192
#: scenarios of 1000 steps fit as ``"steps"``, 1024 of 20 s as ``"blocks"``.
STEPS_BUDGET_BYTES = 2 * 2**30
#: The batch from which ``"auto"`` takes ``"blocks"`` over ``"steps"``: ``python -m
#: tuning.bench grad_split`` (1 s) gave value_and_grad 0.0713 against 0.0754 s at 64 scenarios,
#: 0.240 against 0.224 s at 256, 0.980 against 0.872 s at 1024 (README, Performance).
BLOCKS_MIN_BATCH = 256


def checkpoint_policy(setting, batch: int, horizon: float, dt: float):
    """The reverse-mode policy of the rollouts (:class:`dobjax.simulation.Checkpoint`).

    ``"auto"`` stores one carry per step (``"steps"``: the simplest program to compile, and the
    tuner's default batch of 16 compiles in under 10 s) below :data:`BLOCKS_MIN_BATCH`
    scenarios, one carry per block of steps from there (``"blocks"``: a faster gradient for
    large batches), each while the batch's carries fit in :data:`STEPS_BUDGET_BYTES`, and nests
    sqrt(n) segments (``"segments"``) beyond.
    """
    if setting != "auto":
        return setting
    steps = round(horizon / dt)
    if batch < BLOCKS_MIN_BATCH:
        policy, per_scenario = "steps", STEP_CARRY_BYTES * steps
    else:
        policy, per_scenario = "blocks", BLOCK_CARRY_BYTES * -(-steps // simulation.BLOCK_STEPS)
    return policy if batch * per_scenario <= STEPS_BUDGET_BYTES else "segments"
