"""Test configuration: float64 everywhere and loud rank promotion, as in diffrax's suite.

JAX's persistent compilation cache points at a fresh folder for the session (inherited by the
tests' subprocesses): many tests build the same closed loop from new closures, and XLA then
compiles each distinct program once. Results are those of a fresh compilation.
"""

import atexit
import os
import shutil
import tempfile

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="dobjax-test-jax-cache-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
