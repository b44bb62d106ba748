"""How JAX runs for every command of the toolkit: precision, CPU devices, compilation cache.

The command line (:mod:`tuning.cli`), the benchmark's measurement processes
(``python -m tuning.bench``) and the notebooks configure JAX through this module alone. It
imports nothing of the project and imports JAX only inside :func:`configure_jax` and
:func:`use_float64`, so :func:`cpu_devices` can still act before JAX is first imported.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

#: The persistent compilation cache's folder when ``DOBJAX_CACHE_DIR`` is unset (relative to the
#: working folder).
DEFAULT_CACHE_DIR = ".cache/jax"


def cpu_devices() -> None:
    """One JAX CPU device per core (before JAX is imported), so batches shard over every core.

    XLA runs one program on one core; ``dobjax evaluate``, ``dobjax bench`` and the tuning step
    (:func:`tuning.sharding.spread_batch`) split their batch over ``jax.local_devices()``, which
    on a CPU-only machine then means every core.
    ``DOBJAX_CPU_DEVICES`` overrides the count; an ``XLA_FLAGS`` that already sets it wins, and
    once JAX is imported this does nothing.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags or "jax" in sys.modules:
        return
    count = int(os.environ.get("DOBJAX_CPU_DEVICES") or os.cpu_count() or 1)
    if count > 1:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}".strip()


def use_float64() -> None:
    """Float64, the reference precision of the toolkit (``jax_enable_x64``)."""
    import jax

    jax.config.update("jax_enable_x64", True)


def compilation_cache() -> None:
    """JAX's persistent compilation cache in ``$DOBJAX_CACHE_DIR`` (an empty value turns it
    off), by default :data:`DEFAULT_CACHE_DIR`; a ``JAX_COMPILATION_CACHE_DIR`` set by the user
    is left to JAX when ``DOBJAX_CACHE_DIR`` is unset."""
    import jax

    folder = os.environ.get("DOBJAX_CACHE_DIR")
    if folder is None and os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    folder = DEFAULT_CACHE_DIR if folder is None else folder
    if folder:
        jax.config.update("jax_compilation_cache_dir", str(Path(folder).absolute()))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def configure_jax() -> None:
    """Everything a command needs, in order: :func:`cpu_devices` (before JAX is imported),
    :func:`use_float64` and :func:`compilation_cache`."""
    cpu_devices()
    use_float64()
    compilation_cache()
