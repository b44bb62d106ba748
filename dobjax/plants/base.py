"""The plant interface: a fully actuated mechanical system as a few pure JAX functions.

A :class:`Plant` holds, for ``n`` degrees of freedom and the state
``x = [q1, q1', ..., qn, qn']``:

- ``dynamics(params, x, u, d) -> x'`` (shape ``(2n,)``): the true plant, with input ``u`` and
  external disturbance ``d`` (each ``(n,)``);
- ``inverse(params, x, v) -> u``: the nominal-model inverse of the computed-torque law
  (Section 3.2): the input that makes the model ``params`` accelerate as ``q'' = v`` when
  undisturbed. Through it every such plant becomes ``n`` double integrators plus a lumped
  disturbance, and the DOB of Eqs. (2)-(5) applies per axis;
- optionally ``input_response(params, x, w) -> M(q)^-1 w``: the change of ``q''`` that a change
  ``w`` of the input makes, for a plant whose acceleration is affine in ``u``
  (``M(q) q'' + h(q, q') = u - d``). The DOB's anti-windup needs that change at every
  controller step (:meth:`Plant.acceleration_change`); without the hook it is the difference of
  two ``dynamics`` calls.

``x`` reaches both as a ``(2n,)`` array or as the tuple of its ``2n`` components (the rollout
splits it once per stage, :func:`dobjax.fastmath.unstack`); read it with ``x[i]``. ``params`` is
any pytree of arrays (a ``NamedTuple`` of scalars, typically), so a batch of plants is the same
pytree with a leading axis. ``out_of_range(x) -> bool`` optionally marks states that have left
the plant's meaningful region (the arm's length through zero): the rollout then flags the
scenario as diverged, as it does for a non-finite state (docs/conventions.md#divergence).

A plant is a static value (hashable; compare by identity): build it once, at module level, and
hand it to :func:`dobjax.simulation.rollout` and the controller factories (docs/plants.md).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax.numpy as jnp
from jax import Array


class Plant(NamedTuple):
    """A fully actuated mechanical plant; see the module docstring."""

    name: str
    dof: int  # n, the number of positions q (the state has 2n components)
    dynamics: Callable[[Any, Any, Array, Array], Array]  # (params, x, u, d) -> x'
    inverse: Callable[[Any, Any, Array], Array]  # (params, x, v) -> u giving q'' = v
    axes: tuple[str, ...] = ()  # a name per position, for files and tables ("q1", ... if empty)
    out_of_range: Callable[[Array], Array] | None = None  # (x) -> bool: left the valid region
    input_response: Callable[[Any, Any, Array], Array] | None = None  # (params, x, w) -> M^-1 w
    #: the integrator's stages after the first compiled once, in a loop
    #: (:func:`dobjax.integrate.explicit_rk_rolled`): for dynamics that are a large program
    rolled_stages: bool = False

    def axis_names(self) -> tuple[str, ...]:
        return self.axes or tuple(f"q{i + 1}" for i in range(self.dof))

    def accelerations(self, params, x, u, d) -> Array:
        """``q''`` of the plant, shape ``(n,)``: the odd components of ``dynamics``."""
        return jnp.asarray(self.dynamics(params, x, u, d))[1::2]

    def acceleration_change(self, params, x, u, u_new) -> Array:
        """``q''(u_new) - q''(u)`` undisturbed, shape ``(n,)``: ``input_response`` of
        ``u_new - u`` where the plant has one (one solve with the mass matrix), else the
        difference of two :meth:`accelerations`. Either is exactly zero where ``u_new == u``."""
        if self.input_response is not None:
            return jnp.asarray(self.input_response(params, x, jnp.asarray(u_new) - u))
        zero = jnp.zeros_like(u)
        return self.accelerations(params, x, u_new, zero) - self.accelerations(params, x, u, zero)


def positions(x) -> tuple:
    """The positions ``(q1, ..., qn)`` of a state array or component tuple."""
    return tuple(x[0::2]) if isinstance(x, tuple) else tuple(x[i] for i in range(0, len(x), 2))


def make_plant(
    name: str,
    dof: int,
    dynamics,
    inverse,
    *,
    axes: tuple[str, ...] = (),
    out_of_range=None,
    input_response=None,
    rolled_stages: bool = False,
) -> Plant:
    """A :class:`Plant`, checked: ``dof`` a positive integer, one axis name per position."""
    if isinstance(dof, bool) or not isinstance(dof, int) or dof < 1:
        raise ValueError(f"a plant needs a positive whole number of degrees of freedom: {dof!r}")
    if axes and len(axes) != dof:
        raise ValueError(f"plant {name!r} has {dof} degrees of freedom but {len(axes)} axis names")
    if not (callable(dynamics) and callable(inverse)):
        raise ValueError(f"plant {name!r} needs callable dynamics and inverse")
    if input_response is not None and not callable(input_response):
        raise ValueError(f"plant {name!r}: input_response must be callable or None")
    return Plant(name, dof, dynamics, inverse, tuple(axes), out_of_range, input_response,
                 bool(rolled_stages))  # fmt: skip
