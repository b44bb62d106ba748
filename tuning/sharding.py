"""How a batch of scenarios spreads over the devices: the one place that builds a device mesh.

Every batched job splits its leading (scenario) axis over a one-axis mesh of the devices: the
tuning step's training batch (:func:`spread_batch`), the benchmark's batches
(:func:`batch_sharding`), ``dobjax evaluate``'s chunks and the programs of the program cache
(:func:`mesh`, :func:`split`, :func:`replicated`). The command line exposes one CPU device per
core (:mod:`tuning.runtime`), so on a CPU-only machine this means every core.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

#: The name of the mesh's one axis.
AXIS = "batch"


def mesh(devices=None) -> Mesh:
    """A one-axis mesh (:data:`AXIS`) of ``devices`` (default: every local device)."""
    return Mesh(np.asarray(list(jax.local_devices() if devices is None else devices)), (AXIS,))


def split(m: Mesh, ndim: int = 1, axis: int = 0) -> NamedSharding:
    """Axis ``axis`` of an ``ndim``-dimensional array split over the mesh ``m``."""
    spec = [None] * ndim
    spec[axis] = AXIS
    return NamedSharding(m, PartitionSpec(*spec))


def replicated(m: Mesh) -> NamedSharding:
    """A whole copy on every device of ``m``."""
    return NamedSharding(m, PartitionSpec())


def batch_sharding(n: int, ndim: int = 1, axis: int = 0) -> NamedSharding | None:
    """How to spread axis ``axis`` (of length ``n``) of an ``ndim``-dimensional array over every
    local device: a ``NamedSharding``, or ``None`` with one device or when ``n`` does not divide
    evenly."""
    devices = jax.local_devices()
    if len(devices) < 2 or n % len(devices):
        return None
    return split(mesh(devices), ndim, axis)


def spread_batch(tree):
    """``tree`` (leading batch axis on its leaves) constrained, inside a jitted function, to lie
    spread over every local device as :func:`batch_sharding` gives; a leaf without the batch
    axis, or a batch that does not divide, is left as it is.

    A batch handed in from outside carries its own sharding (``dobjax evaluate``, ``dobjax
    bench``), but the tuner's training batch is a constant of its step, which XLA would run on
    one device: spread, a step of the default tuning (16 scenarios, 5 s) takes 0.157 s instead
    of 0.266 s.
    """
    n = jax.tree.leaves(tree)[0].shape[0]

    def spread(a):
        batched = jnp.ndim(a) >= 1 and jnp.shape(a)[0] == n
        sharding = batch_sharding(n, jnp.ndim(a)) if batched else None
        return a if sharding is None else jax.lax.with_sharding_constraint(a, sharding)

    return jax.tree.map(spread, tree)
