"""``dobjax bench``'s per-plant rows (tuning.bench.workers ``plants``): the arm beside the URDF
examples (planar3, the 7-joint arm), each from its config, and their table."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tuning.bench import harness, report, workers

# compiles both plants' rollouts and gradients: 87 s on the loaded 2-core machine, so in
# .ci/run's -m slow step, not the default run
pytestmark = [pytest.mark.expensive, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]


def test_plant_rows_measure_the_arm_and_the_urdf_example():
    cwd = os.getcwd()
    try:
        os.chdir(ROOT)  # the config's URDF path is from the current folder
        params = {**harness.SIZES[True]["plants"], "min_time_s": 0.0, "max_repeats": 2}
        rows = workers._worker_plants({**params, "configs": list(params["configs"])})["rows"]
    finally:
        os.chdir(cwd)
    assert [(r["plant"], r["dof"]) for r in rows] == [("arm", 2), ("planar3", 3), ("arm7", 7)]
    for r in rows:
        assert r["steps"] == 50 and r["batch"] == 2
        assert r["forward_scenario_steps_per_s"] > 0 and r["grad_scenario_steps_per_s"] > 0
        # the gradient costs more than the cost alone, which it includes
        assert r["grad_seconds"] > r["cost_seconds"] > 0 and r["grad_ratio"] > 1
    table = report.plants_table(rows)
    assert any(line.startswith("| planar3 | 3 | 2 |") for line in table)
    assert report.plants_table(None) == []
