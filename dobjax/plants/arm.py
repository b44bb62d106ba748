"""The telescopic arm of Section 4.1 as a :class:`~dobjax.plants.base.Plant` (``n = 2``).

The equations are :mod:`dobjax.plant`'s (:func:`~dobjax.plant.arm_dynamics` and its nominal
inverse). The arm has a region of validity: a length at or below ``min_length`` (the arm
through zero) or above ``max_length`` (an unstable loop growing without bound) ends the
rollout as diverged (docs/conventions.md#divergence).
"""

from __future__ import annotations

import functools

from dobjax.plant import ArmParams, arm_dynamics, nominal_inverse
from dobjax.plants.base import Plant, make_plant

__all__ = ["ARM", "ArmParams", "plant"]


@functools.cache
def plant(min_length: float = 1e-3, max_length: float = 100.0) -> Plant:
    """The arm, flagging lengths ``l <= min_length`` or ``l > max_length`` [m] as diverged.

    Cached: the same bounds give the same (identical) plant, so compiled programs are reused.
    """
    if not 0.0 <= min_length < max_length:
        raise ValueError(
            f"need 0 <= min_length < max_length, got min_length={min_length}, "
            f"max_length={max_length}"
        )

    def out_of_range(x):
        return (x[2] <= min_length) | (x[2] > max_length)

    return make_plant(
        "arm", 2, arm_dynamics, nominal_inverse, axes=("phi", "l"), out_of_range=out_of_range
    )


#: The arm with the default bounds (1 mm, 100 m).
ARM = plant()
