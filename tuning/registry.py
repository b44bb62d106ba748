"""The controllers the commands know, by name: the one place that lists them.

Each :class:`Entry` is a controller's spec: its display name, the factory that designs it on a
model, its parameterisation (the name of its map in
:data:`tuning.parameterisation.PARAMETERISATIONS`, which also says what a gain file derives from
the gains), the paper's gains by plant (Section 5: the arm's) and the per-axis start on any
other plant, and the default integration step of ``dobjax tune`` and ``dobjax evaluate``. The
command line's choices, the config's validation, the parameterisation, the gain files, the
objective, the evaluation and the benchmark read it; none of them branches on a name.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax.numpy as jnp

from dobjax import controllers as ctl
from dobjax import paper
from dobjax.controllers.base import Controller
from dobjax.design import coefficients_from_poles
from tuning import plants


class Entry(NamedTuple):
    name: str
    display: str  # the name in prose and figures
    factory: Callable[..., Controller]  # factory(model, plant=...): designed on a model
    parameterisation: str  # its key in tuning.parameterisation.PARAMETERISATIONS
    dt: float  # default integration step [s] of tune and evaluate
    # the tuner's default start on the plants the paper designs it for, by plant name (the
    # gains of Section 5 on the arm)
    gains: Mapping[str, Callable[[], Any]]
    # the start on any other plant, from each axis's bandwidth factor (start_bandwidth: ones
    # unless the plant gives its inertias), one per axis
    per_axis: Callable[[tuple[float, ...]], Any] | None = None
    anti_windup: bool = False  # factory(..., input_limit=) drives its states by the applied input

    def paper_gains(self) -> Any:
        """The gains of Section 5, on the arm."""
        return self.gains[plants.ARM_SPEC.name]()


#: The adaptive loop is stiff (closed-loop Jacobian eigenvalues near 1e3 1/s at the paper's
#: gains): at 2.5e-4 its held-out metrics move by well under 1% at a quarter of the step, which
#: every tuned gain set is checked for. The others run at the paper's step.
CONTROLLERS: dict[str, Entry] = {
    e.name: e
    for e in (
        Entry(
            "dob", "DOB", ctl.dob, "dob", paper.DT, {plants.ARM_SPEC.name: paper.dob_gains},
            lambda r: _dob_per_axis(r), anti_windup=True,
        ),
        Entry(
            "sliding_mode", "sliding mode", ctl.sliding_mode, "sliding_mode", paper.DT,
            {plants.ARM_SPEC.name: paper.sliding_mode_gains},
            lambda r: ctl.SlidingModeGains(*(jnp.full(len(r), v) for v in (15.0, 25.0, 0.05))),
        ),
        Entry(
            "adaptive", "adaptive", ctl.adaptive, "adaptive", 2.5e-4,
            {plants.ARM_SPEC.name: paper.adaptive_gains},
        ),
        Entry(
            "computed_torque", "computed torque", ctl.computed_torque, "computed_torque",
            paper.DT, {plants.ARM_SPEC.name: paper.computed_torque_gains},
            lambda r: ctl.ComputedTorqueGains(_tracking(r)),
        ),
    )
}  # fmt: skip

#: The names, in the order the command line offers them.
NAMES: tuple[str, ...] = tuple(CONTROLLERS)


def get(name: str) -> Entry:
    """The entry of that name; ``ValueError`` naming it if there is none."""
    try:
        return CONTROLLERS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown controller {name!r}") from None


def _tracking(r: tuple[float, ...]) -> jnp.ndarray:
    """The paper's tracking gains (28, 400: a natural frequency of 20 1/s, damping 0.7) with
    each axis's poles scaled by its factor: ``[28 r_i, 400 r_i^2]`` per axis."""
    kv, kp = paper.K_TRACKING[:2]
    return jnp.asarray([g for f in r for g in (kv * f, kp * f * f)])


def _dob_per_axis(r: tuple[float, ...]) -> ctl.DOBGains:
    """The paper's DOB design on every axis: gains 28 and 400, poles (-6, -8), Q = 20 I, each
    axis's tracking and observer poles scaled by its factor ``r_i`` (1: the paper's)."""
    obs = [jnp.asarray(coefficients_from_poles(*(f * p for p in paper.DOB_OBSERVER_POLES)))
           for f in r]  # fmt: skip
    return ctl.make_dob_gains(
        _tracking(r), jnp.stack(obs), paper.DOB_Q_SCALE * jnp.stack([jnp.eye(2)] * len(r))
    )


#: The largest factor :func:`start_bandwidth` gives an axis (its tracking poles then have a
#: natural frequency of 80 1/s, its observer poles -24 and -32: within the default pole bound).
MAX_BANDWIDTH = 4.0


def start_bandwidth(spec: plants.PlantSpec) -> tuple[float, ...]:
    """Each axis's bandwidth factor for the per-axis start: ones, unless the plant gives the
    diagonal of its nominal mass matrix at the start (``spec.inertia``, a URDF plant's); then
    ``(M_max / M_ii)^(1/4)``, at most :data:`MAX_BANDWIDTH`: the joint with the largest inertia
    keeps the paper's design, a lighter one, which the same torque accelerates more, is made
    faster (docs/urdf.md#start-gains)."""
    n = spec.plant.dof
    if spec.inertia is None:
        return (1.0,) * n
    m = [float(v) for v in spec.inertia]
    top = max(m)
    return tuple(min(MAX_BANDWIDTH, (top / v) ** 0.25) for v in m)


def controller(name: str, model: Any = None, *, plant: str = "arm", input_limit=None) -> Controller:
    """The controller of that name for the plant of that name (:mod:`tuning.plants`), designed
    on ``model`` (by default the plant's nominal model: the paper's for the arm). An
    ``input_limit`` (the actuator's bound per input) reaches the controllers with an
    anti-windup (the DOB's, docs/deployment.md#anti-windup); the others ignore it.

    ``ValueError`` if the controller does not exist for that plant (the adaptive one is the
    arm's alone)."""
    spec, entry = plants.get(plant), get(name)
    model = spec.nominal if model is None else model
    if entry.anti_windup and input_limit is not None:
        return entry.factory(model, plant=spec.plant, input_limit=tuple(input_limit))
    return entry.factory(model, plant=spec.plant)


def available(name: str, plant: str = "arm") -> bool:
    """Whether the controller of that name has gains, and so a start, on that plant (without
    computing them; ``ValueError`` for an unknown name)."""
    entry, spec = get(name), plants.get(plant)
    return _paper(entry, spec) is not None or entry.per_axis is not None


def _paper(entry: Entry, spec: plants.PlantSpec):
    """The entry's gains for the plant the paper designs it for, if ``spec`` is that plant (not
    a URDF robot of the same name)."""
    try:
        known = plants.get(spec.name) is spec
    except ValueError:
        known = False
    return entry.gains.get(spec.name) if known else None


def paper_gains(name: str, plant: str = "arm"):
    """The tuner's default start for the controller of that name: the paper's gains on the arm
    (Section 5), the paper's per-axis design repeated on every axis of another plant.

    ``ValueError`` if the controller has neither for that plant (the adaptive one is the arm's
    alone)."""
    if not available(name, plant):
        raise ValueError(f"controller {name!r} has no gains for plant {plant!r}")
    entry, spec = get(name), plants.get(plant)
    start = _paper(entry, spec)
    return start() if start is not None else entry.per_axis(start_bandwidth(spec))
