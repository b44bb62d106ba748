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


def test_the_tune_table_names_each_quantity_with_its_unit():
    from tuning import plants, tune

    m = {**METRICS, "max_abs_control": [1.0, 2.0], "saturated_fraction": [0.0, 0.0]}
    held = {"start": m, "tuned": m, "tuned_quarter_step": m,
            "rms_error_change_at_quarter_step": None}  # fmt: skip
    urdf = {"urdf": "robots/planar3.urdf"}
    names = plants.get(urdf).axes
    for plant, axes, inputs, rates in (
        ("arm", "phi [rad], l [m]", "u1 [N m], u2 [N]", "u1 [N m/s], u2 [N/s]"),
        ("two_link", "q1 [rad], q2 [rad]", "u1 [N m], u2 [N m]", "u1 [N m/s], u2 [N m/s]"),
        (urdf, ", ".join(f"{n} [rad]" for n in names), "u1 [N m], u2 [N m], u3 [N m]",
         "u1 [N m/s], u2 [N m/s], u3 [N m/s]"),
    ):  # fmt: skip
        head = tune.report({"plant": plant, "heldout": held}).splitlines()[0]
        assert f"mean RMS error ({axes})" in head, head
        assert f"RMS control ({inputs})" in head and f"peak control ({inputs})" in head, head
        assert f"variation ({rates})" in head, head
