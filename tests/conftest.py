"""Test configuration: float64 everywhere and loud rank promotion, as in diffrax's suite.

JAX's persistent compilation cache points at a fresh folder for the session (inherited by the
tests' subprocesses): many tests build the same closed loop from new closures, and XLA then
compiles each distinct program once. Results are those of a fresh compilation.

The suite is mostly XLA compiles. On the CPU, XLA compiles with its older fusion emitters
(``--xla_cpu_use_fusion_emitters=false``, the option :func:`tuning.programs.quick_compile_options`
gives the tuning step and ``dobjax reproduce``), which compile a rollout several times faster;
they round a few results differently in the last bit, within every tolerance of the suite.
``DOBJAX_TEST_XLA_DEFAULTS=1`` runs the suite under XLA's defaults instead. The tests'
subprocesses inherit the setting (``helpers.cli_env``).
"""

import atexit
import os
import shutil
import tempfile

if not os.environ.get("DOBJAX_TEST_XLA_DEFAULTS"):  # the suite's XLA option, before JAX
    _flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in _flags:
        os.environ["XLA_FLAGS"] = f"{_flags} --xla_cpu_use_fusion_emitters=false".strip()

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="dobjax-test-jax-cache-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
