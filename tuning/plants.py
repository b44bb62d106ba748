"""The plants the commands know, by name (config key ``"plant"``, flag ``--plant``).

Each :class:`PlantSpec` holds what the edge needs of a plant (:mod:`dobjax.plants`): the
:class:`~dobjax.plants.Plant` itself, the nominal model the controllers are designed on, the
default scenario at the centre of its distribution, the distribution's JSON defaults (so that
``{"plant": "two_link"}`` alone is a complete config), which parameters must be positive, the
per-axis error weights of the tuning cost, the axes' units in reports and the plant's own checks
of a config's distribution (the arm's initial length). :func:`register` adds a user's plant, after
which ``tune``, ``evaluate`` and the Python API take it by name (docs/plants.md).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from dobjax import paper
from dobjax.plants import ARM, two_link
from tuning.plantspec import PlantSpec

#: The simulation's bounds on the arm length [m] (``dobjax.simulation.rollout``'s defaults): an
#: arm at or below MIN_LENGTH, or beyond MAX_LENGTH, counts as diverged.
MIN_LENGTH, MAX_LENGTH = 1e-3, 100.0


def _check_arm_length(dist) -> str | None:
    """The arm's initial length, the reference's l_d(0) plus the offset: a range of which every
    draw starts the arm out of bounds diverges in every scenario at t = 0 (a range partly out of
    bounds is a way to test the divergence path: tests/test_evaluate.py)."""
    from dobjax.scenario import initial_state

    off = dist.initial_offset[ARM_SPEC.components.index("l")]
    l_ref = float(initial_state(dist.centre)[2])
    if not l_ref + off.high > MIN_LENGTH:
        return (
            f"config key 'distribution.initial_offset.l' = {off.high:g} starts the arm at "
            f"{l_ref + off.high:g} m, at or below the {MIN_LENGTH:g} m at which the simulation "
            "stops it as diverged"
        )
    if not l_ref + off.low < MAX_LENGTH:
        return (
            f"config key 'distribution.initial_offset.l' = {off.low:g} starts the arm at "
            f"{l_ref + off.low:g} m, beyond the {MAX_LENGTH:g} m at which the simulation "
            "stops it as diverged"
        )
    return None


def _distribution(params: dict, bias) -> dict:
    return {
        "params": params,
        "amplitude_scale": [0.75, 1.25],
        "frequency_scale": [0.9, 1.1],
        "phase": [0.0, 2.0 * math.pi],
        "bias": bias,
    }


ARM_SPEC = PlantSpec(
    "arm",
    ARM,
    paper.NOMINAL_PARAMS,
    paper.scenario,
    _distribution(
        {
            "M": [1.3, 1.7],
            "alpha_m": {"low": 0.25, "high": 0.5, "log": True},
            "alpha_s": [0.65, 1.05],
            "alpha_f": [0.3, 0.6],
            "k_m": {"low": 0.25, "high": 0.5, "log": True},
            "k_s": [0.65, 1.05],
            "k_f": [0.3, 0.6],
            "g": 9.81,
        },
        0.0,
    ),
    frozenset({"M", "alpha_m", "k_m"}),
    # the arm is about 1 m long: an angle error of 1 rad moves the tip about 1 m, as does a
    # length error of 1 m, so weights (1 m^2/rad^2, 1) make the cost a tip displacement in m^2
    (1.0, 1.0),
    "the telescopic arm of Section 4.1",
    implied=True,
    units=("rad", "m"),
    checks=(_check_arm_length,),
)

TWO_LINK_SPEC = PlantSpec(
    "two_link",
    two_link.PLANT,
    two_link.NOMINAL_PARAMS,
    two_link.scenario,
    _distribution(
        {
            "m1": [1.0, 1.4],
            "m2": [1.0, 2.0],
            "l1": 1.0,
            "lc1": 0.5,
            "lc2": [0.5, 0.75],
            "I1": [0.08, 0.12],
            "I2": [0.08, 0.2],
            "f1": [0.2, 0.6],
            "f2": [0.2, 0.6],
            "g": 9.81,
        },
        [-2.0, 2.0],
    ),
    frozenset({"m1", "m2", "l1", "lc1", "lc2", "I1", "I2"}),
    (1.0, 1.0),  # both joints in rad
    "the planar two-link arm (dobjax.plants.two_link)",
    units=("rad", "rad"),
)

_PLANTS: dict[str, PlantSpec] = {s.name: s for s in (ARM_SPEC, TWO_LINK_SPEC)}
#: The plants this package ships, which :func:`register` does not replace.
SHIPPED: frozenset[str] = frozenset(_PLANTS)


def names() -> tuple[str, ...]:
    return tuple(_PLANTS)


def get(name) -> PlantSpec:
    """The spec of that name, or of a URDF file's robot for ``{"urdf": path}``
    (:func:`tuning.urdf.plant_spec`, built once per file version); ``ValueError`` naming it if
    there is none."""
    if isinstance(name, Mapping):
        from tuning import urdf

        return urdf.plant_spec(name)
    try:
        return _PLANTS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown plant {name!r}") from None


def describe(name) -> str:
    """A plant as a message names it, in plain text: ``'two_link'``, or a URDF robot's file
    (with its kept joints where a ``joints`` is given)."""
    if isinstance(name, Mapping):
        path = name.get("urdf")
        text = f"the URDF robot at {path}" if isinstance(path, str) else "a URDF robot"
        joints = name.get("joints")
        if isinstance(joints, list | tuple) and joints:
            text += " (joints " + ", ".join(str(j) for j in joints) + ")"
        return text
    return repr(name)


def same(a, b) -> bool:
    """Whether two plant references name the same plant: equal names, or URDF robots whose
    resolved files, contents (a recorded SHA-256, else the file's) and resolved options match
    (:func:`tuning.urdf.identity`), whatever the spelling of the path."""
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        from tuning import urdf

        return urdf.identity(a) == urdf.identity(b)
    if isinstance(a, Mapping) or isinstance(b, Mapping):
        return False
    return a == b


def register(spec: PlantSpec) -> PlantSpec:
    """Makes a user's plant known by ``spec.name`` (replacing one of the same name, except the
    shipped ones). Its default distribution must name every parameter of ``spec.nominal``."""
    if spec.name in SHIPPED and _PLANTS[spec.name] is not spec:
        raise ValueError(f"plant name {spec.name!r} is taken by a shipped plant")
    fields = set(type(spec.nominal)._fields)
    given = set(spec.distribution.get("params", {}))
    if given != fields:
        raise ValueError(
            f"plant {spec.name!r}: the distribution's params {sorted(given)} must be the "
            f"parameters {sorted(fields)}"
        )
    if len(spec.error_weights) != spec.plant.dof:
        raise ValueError(f"plant {spec.name!r}: one error weight per axis ({spec.plant.dof})")
    _PLANTS[spec.name] = spec
    return spec
