"""dobjax: differentiable simulation and gain tuning of disturbance-observer-based control.

Implements "Disturbance Observer Based Tracking Control" (the telescopic robot arm, the DOB with
its Lyapunov estimation law and correction gain K_o of Eq. (5), and the comparison controllers).
Pure JAX: every function is written for one scenario and batches with ``jax.vmap``.
:func:`simulate` is the one entry point of the closed loop (:mod:`dobjax.simulation`). The plant
is an argument (:mod:`dobjax.plants`): the arm by default, the two-link arm, or your own.
"""

from dobjax import (
    controllers,
    design,
    integrate,
    loop,
    metrics,
    paper,
    plant,
    plants,
    record,
    scenario,
    simulation,
)
from dobjax.loop import ActuatorLimit, ClosedLoop, NoisySensor, SampledData
from dobjax.metrics import Metrics, compute_metrics
from dobjax.simulation import (
    Checkpoint,
    SaveFinal,
    SaveInputs,
    SaveSummary,
    SaveTrajectory,
    Trajectory,
    rollout,
    simulate,
)

__version__ = "0.1.0"

__all__ = [
    "ActuatorLimit",
    "Checkpoint",
    "ClosedLoop",
    "Metrics",
    "NoisySensor",
    "SampledData",
    "SaveFinal",
    "SaveInputs",
    "SaveSummary",
    "SaveTrajectory",
    "Trajectory",
    "compute_metrics",
    "controllers",
    "design",
    "integrate",
    "loop",
    "metrics",
    "paper",
    "plant",
    "plants",
    "record",
    "rollout",
    "scenario",
    "simulate",
    "simulation",
]
