"""Float32 against the float64 reference: where single precision is acceptable."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dobjax
from dobjax import paper


def _cast(tree, dtype):
    return jax.tree.map(lambda a: jnp.asarray(a, dtype), tree)


@pytest.mark.expensive
@pytest.mark.parametrize("name", ["dob", "computed_torque"])
def test_float32_rollout_stays_float32_and_matches_float64(name):
    s = paper.setups()[name]
    run = jax.jit(lambda g, sc: dobjax.rollout(s.controller, g, sc, horizon=1.5))
    m64 = dobjax.compute_metrics(run(s.gains, paper.scenario()))
    traj32 = run(_cast(s.gains, jnp.float32), _cast(paper.scenario(), jnp.float32))
    m32 = dobjax.compute_metrics(traj32)
    assert traj32.x.dtype == jnp.float32 and m32.rms_error.dtype == jnp.float32
    for field in ("rms_error", "rms_error_after_1s", "max_abs_error", "rms_control"):
        a, b = np.asarray(getattr(m32, field), np.float64), np.asarray(getattr(m64, field))
        np.testing.assert_allclose(a, b, rtol=1e-4, err_msg=field)
