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


#: The tests left out of the everyday subset (``-m "not slow and not expensive"``): whole
#: commands and the tuner's compiled programs (these files), and single tests of other files that
#: compile long rollouts or gradients (these names, parametrised or not). Each took 5 s or more
#: in a full run on the project's 2-core machine.
EXPENSIVE_FILES = {
    "test_bench.py",
    "test_cli.py",
    "test_deploy.py",
    "test_evaluate.py",
    "test_fuzz.py",
    "test_gradients.py",
    "test_multihost.py",
    "test_objective.py",
    "test_optimise.py",
    "test_regression.py",
    "test_spread.py",
    "test_tune_cli.py",
    "test_validation.py",
}
EXPENSIVE_TESTS = {
    "test_adaptive_input_gain_estimates_respect_the_floor",
    "test_checkpoint_segments_cover_any_step_count",
    "test_correction_gain_derivatives_match_finite_differences",
    "test_default_step_is_converged",
    "test_divergence_is_flagged_and_frozen",
    "test_dob_agrees_with_solve_ivp_dop853",
    "test_dob_on_the_two_link_arm_rejects_the_disturbance_better_than_computed_torque",
    "test_dob_variants_run_and_differ",
    "test_end_to_end_gradient_through_lyapunov_and_gain",
    "test_float32_rollout_stays_float32_and_matches_float64",
    "test_integrated_K_o_stays_at_the_steady_solution",
    "test_jit_and_vmap",
    "test_length_limits_trigger_at_the_first_crossing",
    "test_measurement_noise",
    "test_no_divergence_flag_on_paper_scenario",
    "test_nonfinite_state_is_flagged",
    "test_only_the_bad_scenario_is_flagged_in_a_batch",
    "test_parameterisation_is_differentiable",
    "test_pendulum_gradient_matches_finite_differences",
    "test_pendulum_rollout_matches_a_python_loop_of_rk4_steps",
    "test_pendulum_tune_lowers_its_cost_and_held_out_error",
    "test_rollout_equals_python_loop_of_rk4_steps",
    "test_rollout_final_is_the_trajectory_end",
    "test_sampled_batch_matches_the_recorded_version",
    "test_sliding_surface_along_a_rollout",
    "test_summary_and_trajectory_agree_on_divergence",
    "test_summary_checkpoint_gives_the_same_value_and_gradient",
    "test_summary_metrics_equal_trajectory_metrics",
    "test_vmap_over_scenarios_equals_loop",
    # 4 s or more in the everyday subset's run on the final tree of the deployment work
    "test_computed_torque_steady_error_is_bias_over_kp",
    "test_constraints_are_the_pole_slacks_then_the_margins",
    "test_correction_gain_random",
    "test_indexed_draws_do_not_depend_on_the_batch",
    "test_integrated_K_o_converges_from_half",
    "test_margin_gradient_matches_finite_differences",
    "test_metric_is_accurate_on_a_coarse_grid",
    "test_noise_draws",
    "test_order_on_dob_closed_loop",
    "test_same_key_same_draws",
    "test_slack_is_positive_at_the_paper_gains",
    "test_the_tuner_next_to_the_pole_bound_rolls_out_only_feasible_gains",
    "test_vmap_over_batch_of_params_equals_loop",
    "test_vmapped_rollout_over_a_sampled_batch",
}

#: Whole-command runs of a minute or more, moved out of the default run into ``-m slow``
#: (which ``.ci/run`` runs as a step of its own), so that the default run stays short.
SLOW_TESTS = {
    "test_continuation_tunes_the_ideal_loop_first_and_resumes_bit_for_bit",
    "test_fuzz_fast",
    "test_whole_floats_run_end_to_end",
}


def pytest_collection_modifyitems(config, items):
    import pytest

    for item in items:
        name = getattr(item, "originalname", None) or item.name
        if item.path.name in EXPENSIVE_FILES or name in EXPENSIVE_TESTS:
            item.add_marker(pytest.mark.expensive)
        if name in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)
