"""dobjax: differentiable simulation and gain tuning of disturbance-observer-based control.

Implements "Disturbance Observer Based Tracking Control" (the telescopic robot arm, the DOB with
its Lyapunov estimation law and correction gain K_o of Eq. (5), and the comparison controllers).
Pure JAX: every function is written for one scenario and batches with ``jax.vmap``. The plant
is an argument (:mod:`dobjax.plants`): the arm by default, the two-link arm, or your own.
"""

from dobjax import (
    controllers,
    design,
    integrate,
    metrics,
    paper,
    plant,
    plants,
    scenario,
    simulation,
)
from dobjax.metrics import Metrics, compute_metrics
from dobjax.simulation import Trajectory, rollout

__version__ = "0.1.0"

__all__ = [
    "Metrics",
    "Trajectory",
    "compute_metrics",
    "controllers",
    "design",
    "integrate",
    "metrics",
    "paper",
    "plant",
    "plants",
    "rollout",
    "scenario",
    "simulation",
]
