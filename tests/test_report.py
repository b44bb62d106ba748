"""tuning.report: the tables of gain-set files, on hand-made documents."""

from tuning import report

METRICS = {"rms_error": [0.3, 0.2], "rms_control": [1.0, 2.0],
           "control_variation_per_s": [3.0, 4.0], "diverged": 1, "n": 4}  # fmt: skip


def doc(method, tuned_error, initial_cost=None, first_row_cost=None):
    history = {"method": method, "rollouts": 32, "wall_s": 1.0, "final_cost": 1e-3,
               "per_step": [{"cost": first_row_cost}]}  # fmt: skip
    if initial_cost is not None:
        history["initial_cost"] = initial_cost
    return {
        "controller": "dob",
        "config": {"optimizer": {"method": method}},
        "history": history,
        "heldout": {
            "start": METRICS,
            "tuned": {**METRICS, "rms_error": tuned_error},
            "rms_error_change_at_quarter_step": None,
        },
    }


def test_the_paper_row_appears_once_per_controller_and_start():
    docs = [("a.json", doc("lbfgs", [0.01, 0.02], 1.5, 1.2)),
            ("b.json", doc("cmaes", [0.03, 0.04], None, 0.9))]  # fmt: skip
    rows = report.heldout_table(docs).splitlines()[2:]
    assert [r.split("|")[2].strip() for r in rows] == ["paper", "tuned (lbfgs)", "tuned (cmaes)"]


def test_the_initial_cost_is_the_start_s_where_the_file_has_it():
    docs = [("a.json", doc("lbfgs", [0.01, 0.02], 1.5, 1.2)),
            ("b.json", doc("cmaes", [0.03, 0.04], None, 0.9))]  # fmt: skip
    rows = report.optimisation_table(docs).splitlines()[2:]
    assert rows[0].split("|")[6].strip() == "1.5"  # the start, not the first iteration's 1.2
    assert rows[1].split("|")[6].strip() == "0.9"  # CMA-ES: its first generation's best
