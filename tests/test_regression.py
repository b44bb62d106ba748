"""The rollout against the version before the speed-up of issue 5 (tests/data/pre_speedup.npz).

The file holds trajectories and summaries computed by commit ``commit`` (recorded in it) on the
paper's setups and on six sampled scenarios, 1 s each. Every faster code path must reproduce the
states to 1e-10 (relative to each component's scale) and the summaries to 1e-9.
"""

from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import jitted_rollout

from dobjax import paper, simulation
from dobjax.plant import ArmParams
from dobjax.scenario import Disturbance, Reference, Scenario

pytestmark = pytest.mark.expensive

DATA = np.load(Path(__file__).parent / "data" / "pre_speedup.npz")
HORIZON = 1.0
SETUPS = paper.setups()


def scaled_err(a, b):
    """max over samples of |a - b| / (1 + |b|), per component."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b) / (1.0 + np.abs(b))))


def stored_scenarios() -> Scenario:
    leaves = [DATA[f"scenarios/{i}"] for i in range(17)]
    return Scenario(ArmParams(*leaves[:8]), Reference(*leaves[8:12]), Disturbance(*leaves[12:16]),
                    leaves[16])  # fmt: skip


@pytest.mark.parametrize("name", sorted(SETUPS))
def test_paper_setups_match_the_recorded_version(name):
    s = SETUPS[name]
    dt = float(DATA[f"{name}/dt"])
    tr = jitted_rollout(s.controller, HORIZON, dt)(s.gains, paper.scenario())
    every = round(1e-3 / dt)
    assert scaled_err(tr.x[::every], DATA[f"{name}/x"]) < 1e-10
    assert scaled_err(tr.u[::every], DATA[f"{name}/u"]) < 1e-9
    if name == "dob":
        summ = simulation.rollout_summary(s.controller, s.gains, paper.scenario(), horizon=HORIZON)
        for key, v in summ._asdict().items():
            ref = DATA[f"dob/summary/{key}"]
            np.testing.assert_allclose(np.asarray(v), ref, rtol=1e-9, atol=1e-12, err_msg=key)


@pytest.mark.parametrize("name", ["dob", "computed_torque", "sliding_mode", "adaptive"])
def test_sampled_batch_matches_the_recorded_version(name):
    s = SETUPS[name]
    dt = float(DATA[f"batch/{name}/dt"])
    scs = stored_scenarios()
    summ = jax.jit(
        jax.vmap(
            lambda sc: simulation.rollout_summary(s.controller, s.gains, sc, horizon=HORIZON, dt=dt)
        )
    )(scs)
    np.testing.assert_array_equal(np.asarray(summ.diverged), DATA[f"batch/{name}/diverged"])
    for key, v in summ._asdict().items():
        ref = DATA[f"batch/{name}/summary/{key}"]
        np.testing.assert_allclose(np.asarray(v), ref, rtol=1e-9, atol=1e-12, err_msg=key)
    if name == "dob":
        tr = jax.vmap(lambda sc: jitted_rollout(s.controller, HORIZON, dt)(s.gains, sc))(scs)
        assert scaled_err(tr.x, DATA["batch/dob/x"]) < 1e-10
