"""``python -m tuning.bench KIND PARAMS``: one measurement in this fresh process.

Configures JAX as the command line does (:func:`tuning.runtime.configure_jax`, before JAX is
imported) and runs the worker ``KIND`` of :mod:`tuning.bench.workers` with the JSON ``PARAMS``;
prints its result on one ``BENCH_RESULT`` line.
"""

import sys

from tuning.runtime import configure_jax

configure_jax()

from tuning.bench import workers  # noqa: E402 - after JAX is configured

sys.exit(workers.main(sys.argv[1:]))
