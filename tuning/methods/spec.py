"""What a tuning method declares of itself: a :class:`Spec` (docs/architecture.md#methods).

A method is a module of :mod:`tuning.methods` that ends in one ``SPEC``: its name (the value of
``optimizer.method``, written nowhere else), its config section and that section's declaration
(:mod:`tuning.keys`; the schema collects it), where its budget lives, what it runs in parallel
(for the memory plan), the checks of a config it cannot honour, and ``make(problem, z0)``: the
:class:`tuning.driver.Method` that runs it on a :class:`tuning.problem.Problem` from the
variables ``z0``. Its report (the history rows and the summary) and its checkpoint state are the
driver method's ``step``, ``result``, ``save`` and ``load``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple


class Spec(NamedTuple):
    """A tuning method, as the registry :mod:`tuning.methods` lists it."""

    name: str  # its value of optimizer.method
    doc: str  # one line, for the help of the command line and docs/config.md
    make: Callable[..., Any]  # (problem, z0, starts=None) -> tuning.driver.Method
    budget: tuple[str, str]  # (section, key) of its budget in the config (what --steps sets)
    #: the config section of its own settings and that section's declaration (a
    #: :class:`tuning.keys.Section`), if it has one; a method may read another's section
    section: str | None = None
    settings: type | None = None
    section_doc: str = ""  # the section's heading in docs/config.md
    #: ``parallel(cfg) -> (points, words)``: the points it evaluates at once and how the memory
    #: message names them ("4 starts", "population 8")
    parallel: Callable[[Any], tuple[int, str]] = lambda cfg: (1, "")
    #: its evaluations are forward rollouts only (no reverse pass, so no gradient memory)
    forward_only: bool = False
    #: its progress counts rollouts (a CMA-ES generation counts its batch), not steps
    counts_rollouts: bool = False
    #: it runs from several starting points (``make(problem, z0, starts=X)``, ``training.starts``)
    starts: bool = False
    #: ``check(cfg) -> message or None``: what of a validated config it cannot honour (goals it
    #: cannot keep, an aggregate it does not minimise), refused before any output
    check: Callable[[Any], str | None] = lambda cfg: None
