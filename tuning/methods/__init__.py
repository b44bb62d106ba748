"""The tuning methods, by name: the one place that lists them (docs/architecture.md#methods).

Each method is a module of this package that ends in a :class:`~tuning.methods.spec.Spec`:

- :mod:`~tuning.methods.lbfgs`: L-BFGS on the reverse-mode gradient through the rollout, its
  line search inside the constraints (the default);
- :mod:`~tuning.methods.adam`: optax's Adam with a log-barrier, backtracking into the
  constraints;
- :mod:`~tuning.methods.cmaes`: CMA-ES, gradient-free, on the same rollouts;
- :mod:`~tuning.methods.epigraph`: the worst training scenario as an epigraph, a minimax SQP
  step with L-BFGS's settings.

The schema takes ``optimizer.method``'s choices and the methods' own sections from here; the
command line, the memory plan and ``dobjax compare`` read the specs. A new method is a module
with a ``SPEC`` and a line in :data:`SPECS`; the contract tests (tests/test_contract.py) then run
it through every check.
"""

from __future__ import annotations

from tuning.methods import adam, cmaes, epigraph, lbfgs
from tuning.methods.spec import Spec

#: Every method's spec, by name, in the order the command line offers them.
SPECS: dict[str, Spec] = {s.name: s for s in (lbfgs.SPEC, adam.SPEC, cmaes.SPEC, epigraph.SPEC)}
#: Their names.
NAMES: tuple[str, ...] = tuple(SPECS)
#: The default method (``optimizer.method``).
DEFAULT = lbfgs.SPEC.name


def get(name: str) -> Spec:
    """The spec of that name; ``ValueError`` naming it if there is none."""
    try:
        return SPECS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown tuning method {name!r}") from None
