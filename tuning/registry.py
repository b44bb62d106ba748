"""The controllers the commands know, by name: the one place that lists them.

Each :class:`Entry` holds what the edge needs of a controller besides its parameterisation
(:func:`tuning.parameterisation.for_controller`, which reads the gains this registry gives):
the factory that designs it on a model, the paper's gains (Section 5) and the default
integration step of ``dobjax tune`` and ``dobjax evaluate``. The command line's choices, the
config's validation, the objective, the evaluation and the benchmark read it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

from dobjax import controllers as ctl
from dobjax import paper
from dobjax.controllers.base import Controller
from dobjax.plant import ArmParams


class Entry(NamedTuple):
    name: str
    factory: Callable[[ArmParams], Controller]  # the controller designed on a model
    paper_gains: Callable[[], Any]  # the gains of Section 5 (the tuner's default start)
    dt: float  # default integration step [s] of tune and evaluate


#: The adaptive loop is stiff (closed-loop Jacobian eigenvalues near 1e3 1/s at the paper's
#: gains): at 2.5e-4 its held-out metrics move by well under 1% at a quarter of the step, which
#: every tuned gain set is checked for. The others run at the paper's step.
CONTROLLERS: dict[str, Entry] = {
    e.name: e
    for e in (
        Entry("dob", ctl.dob, paper.dob_gains, paper.DT),
        Entry("sliding_mode", ctl.sliding_mode, paper.sliding_mode_gains, paper.DT),
        Entry("adaptive", ctl.adaptive, paper.adaptive_gains, 2.5e-4),
        Entry("computed_torque", ctl.computed_torque, paper.computed_torque_gains, paper.DT),
    )
}

#: The names, in the order the command line offers them.
NAMES: tuple[str, ...] = tuple(CONTROLLERS)


def get(name: str) -> Entry:
    """The entry of that name; ``ValueError`` naming it if there is none."""
    try:
        return CONTROLLERS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown controller {name!r}") from None


def controller(name: str, model: ArmParams = paper.NOMINAL_PARAMS) -> Controller:
    """The controller of that name, designed on ``model`` (the paper's nominal model)."""
    return get(name).factory(model)


def paper_gains(name: str):
    """The paper's gains for the controller of that name."""
    return get(name).paper_gains()
