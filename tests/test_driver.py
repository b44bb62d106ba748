"""tuning.driver: one driver for every tuner.

Most tests drive a fake tuner (a noisy gradient descent in numpy, with its random generator in
its state: no JAX, milliseconds) through checkpoint and resume, ``stop_after``, progress and the
history; the checkpoint errors of any method are the driver's. Two tests run ``dobjax tune`` on
a tiny config and resume Adam and CMA-ES from their first checkpoint (L-BFGS's resume is
tested in test_tune_cli.py).
"""

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import TINY

from tuning import driver
from tuning.errors import UserError

try:
    import cma  # noqa: F401

    HAVE_CMA = True
except ImportError:
    HAVE_CMA = False


class Fake:
    """Noisy gradient descent on ``|x - 1|^2``: a :class:`tuning.driver.Method` whose every
    step draws from the random generator kept in its state, so that a resume which lost or
    repeated a draw would end elsewhere."""

    name = "fake"

    def __init__(self, steps=7, n=3, seed=0):
        self.total, self.n, self.seed = steps, n, seed
        self.compiles = 0
        self.steps_taken = 0  # steps this object took (not those of a checkpoint)

    def compile(self):
        self.compiles += 1

    def init(self):
        rng = np.random.default_rng(self.seed)
        return {"x": np.zeros(self.n), "k": 0, "rng": rng.bit_generator.state}

    def _cost(self, x):
        return float(np.sum((x - 1.0) ** 2))

    def step(self, state):
        rng = np.random.default_rng()
        rng.bit_generator.state = state["rng"]
        x = state["x"] - 0.3 * 2.0 * (state["x"] - 1.0) + 0.1 * rng.standard_normal(self.n)
        k = state["k"] + 1
        self.steps_taken += 1
        row = {"step": k, "cost": self._cost(x), "x": x.tolist()}
        new = {"x": x, "k": k, "rng": rng.bit_generator.state}
        return new, driver.Step(row, k, 10 * k, f"cost {row['cost']:.3g}")

    def done(self, state):
        return "steps" if state["k"] >= self.total else None

    def result(self, state):
        return state["x"].copy(), {"method": self.name, "steps": state["k"],
                                   "final_cost": self._cost(state["x"])}  # fmt: skip

    def save(self, state):
        return {"x": state["x"]}, {"k": state["k"], "rng": state["rng"]}

    def load(self, arrays, meta):
        x = np.array(driver.array(arrays, "x", np.zeros(self.n)))
        return {"x": x, "k": int(meta["k"]), "rng": meta["rng"]}


def run(method, path, **kw):
    kw.setdefault("checkpoint_every", 2)
    return driver.run(method, checkpoint=path, fingerprint="fp", **kw)


def semantic(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def test_a_run_has_one_row_per_step_the_summary_and_progress(tmp_path):
    m = Fake(steps=5)
    seen = []
    out = run(m, tmp_path / "c.npz", progress=lambda d, t, text: seen.append((d, t, text)))
    assert m.compiles == 1 and m.steps_taken == 5
    assert out.reason == "steps"
    assert [r["step"] for r in out.history] == [1, 2, 3, 4, 5]
    walls = [r["wall_s"] for r in out.history]
    assert walls == sorted(walls) and walls[0] >= 0
    assert list(out.summary) == ["method", "steps", "final_cost", "compile_s"]
    assert out.summary["compile_s"] >= 0 and out.summary["steps"] == 5
    # progress after every step, in the method's units, with its text
    assert seen == [(10 * k, 5, f"cost {r['cost']:.3g}") for k, r in enumerate(out.history, 1)]
    # the last checkpoint holds the whole history and the final state
    saved = driver.load(tmp_path / "c.npz", "fp")
    assert saved.method == "fake" and saved.history == out.history and saved.meta["k"] == 5
    np.testing.assert_array_equal(saved.arrays["x"], out.z)


def test_checkpoints_come_every_n_steps_and_at_the_end(tmp_path):
    m = Fake(steps=5)
    path = tmp_path / "c.npz"
    written = []
    real = driver.save

    def recording(p, method, fingerprint, history, *args):
        written.append(len(history))
        return real(p, method, fingerprint, history, *args)

    driver.save = recording
    try:
        run(m, path, checkpoint_every=2)
    finally:
        driver.save = real
    assert written == [2, 4, 5]


@pytest.mark.parametrize(("stop_after", "every"), [(1, 1), (3, 2), (4, 2), (6, 3)])
def test_stop_and_resume_is_bit_for_bit_the_uninterrupted_run(tmp_path, stop_after, every):
    whole = run(Fake(), tmp_path / "whole.npz", checkpoint_every=every)
    path = tmp_path / "c.npz"
    first = Fake()
    assert run(first, path, checkpoint_every=every, stop_after=stop_after) is None
    assert first.steps_taken == stop_after
    saved = driver.load(path, "fp")
    kept = stop_after - stop_after % every  # the steps the checkpoint holds
    assert len(saved.history) == kept
    second = Fake()
    out = run(second, path, checkpoint_every=every, resume=True)
    assert second.steps_taken == 7 - kept  # only the rest, from the checkpoint's state
    np.testing.assert_array_equal(out.z, whole.z)  # exactly
    assert out.summary["final_cost"] == whole.summary["final_cost"]
    assert semantic(out.history) == semantic(whole.history)
    assert out.history[:kept] == saved.history  # the rows of the checkpoint, as written
    walls = [r["wall_s"] for r in out.history]
    assert walls == sorted(walls)  # the resumed run's time goes on from the checkpoint's


def test_stop_after_the_end_finishes_the_run(tmp_path):
    out = run(Fake(steps=3), tmp_path / "c.npz", stop_after=3)
    assert out is not None and len(out.history) == 3
    assert run(Fake(steps=3), tmp_path / "d.npz", stop_after=10).reason == "steps"


def test_resume_without_a_checkpoint_starts_from_the_beginning(tmp_path):
    out = run(Fake(), tmp_path / "none.npz", resume=True)
    whole = run(Fake(), tmp_path / "c.npz")
    np.testing.assert_array_equal(out.z, whole.z)


def test_a_finished_checkpoint_resumes_to_the_same_result(tmp_path):
    path = tmp_path / "c.npz"
    whole = run(Fake(), path)
    again = Fake()
    out = run(again, path, resume=True)
    assert again.steps_taken == 0
    np.testing.assert_array_equal(out.z, whole.z)
    assert out.history == whole.history


def test_a_method_done_at_its_start_takes_no_step_and_writes_nothing(tmp_path):
    m = Fake(steps=0)
    out = run(m, tmp_path / "c.npz")
    assert out.history == [] and out.reason == "steps" and m.steps_taken == 0
    np.testing.assert_array_equal(out.z, np.zeros(3))
    assert not (tmp_path / "c.npz").exists()


@pytest.mark.parametrize("what", ["fingerprint", "method"])
def test_a_checkpoint_of_another_run_is_refused(tmp_path, what):
    path = tmp_path / "t.json.ckpt.npz"
    assert run(Fake(), path, stop_after=2) is None
    other = Fake()
    if what == "method":
        other.name = "other"
    fingerprint = "other" if what == "fingerprint" else "fp"
    with pytest.raises(UserError) as e:
        driver.run(other, checkpoint=path, fingerprint=fingerprint, checkpoint_every=2,
                   resume=True)  # fmt: skip
    assert str(e.value) == (
        f"checkpoint '{path}' belongs to another config or start: remove it or drop --resume"
    )
    assert other.steps_taken == 0


@pytest.mark.parametrize(
    "content",
    [b"PK\x03\x04truncated", b"", b"not a zip at all", b"\x93NUMPY garbage"],
    ids=["truncated", "empty", "text", "npy"],
)
def test_a_bad_checkpoint_names_the_file(tmp_path, content):
    """Moved from test_validation.py (there for Adam's and L-BFGS's loaders, now one)."""
    p = tmp_path / "t.json.ckpt.npz"
    p.write_bytes(content)
    with pytest.raises(driver.CheckpointError, match=r"checkpoint '.*t\.json\.ckpt\.npz'") as e:
        driver.load(p, "f")
    assert "\n" not in str(e.value) and str(e.value).endswith("remove it or drop --resume")
    with pytest.raises(driver.CheckpointError, match=r"t\.json\.ckpt\.npz"):
        run(Fake(), p, resume=True)


def test_a_truncated_real_checkpoint_names_the_file(tmp_path):
    """Moved from test_validation.py: a checkpoint reads back; cut short, or with an array of
    another shape, it is a one-line error naming the file."""
    p = tmp_path / "c.npz"
    driver.save(p, "fake", "f", [{"cost": 1.0}], 0.5, {"k": 1}, {"x": np.zeros(3)})
    saved = driver.load(p, "f")
    assert saved.history == [{"cost": 1.0}] and saved.wall_s == 0.5 and saved.meta == {"k": 1}
    p.write_bytes(p.read_bytes()[:-20])
    with pytest.raises(driver.CheckpointError, match=r"c\.npz"):
        driver.load(p, "f")
    driver.save(p, "fake", "fp", [], 0.0, {"k": 1, "rng": {}}, {"x": np.zeros(4)})
    with pytest.raises(driver.CheckpointError, match=r"c\.npz.*shape"):
        run(Fake(), p, resume=True)


def test_the_checkpoint_layout(tmp_path):
    """One layout for every method: a JSON ``meta`` entry beside the method's arrays."""
    p = tmp_path / "c.npz"
    run(Fake(steps=2), p)
    with np.load(p) as data:
        assert sorted(data.files) == ["meta", "state.x"]
        meta = json.loads(str(data["meta"]))
    assert sorted(meta) == ["fingerprint", "format", "history", "method", "state", "wall_s"]
    assert meta["format"] == driver.FORMAT and meta["method"] == "fake"


# ----------------------------------------------------------------------------- L-BFGS in numpy


def rosenbrock(x):
    a, b = x
    f = (1 - a) ** 2 + 100 * (b - a * a) ** 2
    g = np.array([-2 * (1 - a) - 400 * a * (b - a * a), 200 * (b - a * a)])
    return f, g


def lbfgs_tuner(settings, X0):
    """The real L-BFGS method on Rosenbrock's function under ``a < 1.1`` (numpy, no rollout)."""
    from tuning.methods import lbfgs

    def constraint_fn(X):
        X = np.asarray(X)
        return 1.1 - X[:, :1], np.tile([[-1.0, 0.0]], (len(X), 1, 1))

    def evaluate_fn(X):
        out = []
        for x in np.asarray(X):
            f, g = rosenbrock(x)
            out.append(lbfgs.Evaluation(float(f), g, 0, np.zeros(2)))
        return out

    return lbfgs.Tuner(
        settings, constraint_fn=constraint_fn, evaluate_fn=evaluate_fn, points=lambda: X0,
        unravel=np.array, batch=3,
    )  # fmt: skip


def test_the_lbfgs_method_is_the_algorithm_and_resumes_bit_for_bit(tmp_path):
    """Two starts: the driver's run ends where a plain loop of ``lbfgs.run_iteration`` ends,
    and a run stopped at iteration 5 and resumed repeats it exactly."""
    from tuning.methods import lbfgs

    settings = lbfgs.Settings(iterations=40, stall_tol=1e-12, grad_tol=1e-9)
    X0 = np.array([[-1.2, 1.0], [0.5, -0.5]])
    whole = run(lbfgs_tuner(settings, X0), tmp_path / "whole.npz", checkpoint_every=5)
    # the plain loop, as tests/test_lbfgs.py runs it
    tuner = lbfgs_tuner(settings, X0)
    starts = tuner.init().starts
    rows = 0
    while any(st.reason is None for st in starts):
        starts, _ = lbfgs.run_iteration(starts, settings, tuner._constraints, tuner._evaluate)
        rows += 1
    best = min(range(2), key=lambda i: starts[i].f)
    np.testing.assert_array_equal(whole.z, starts[best].x)
    assert len(whole.history) == rows > 7 and whole.reason == starts[best].reason
    assert whole.summary["final_costs"] == [st.f for st in starts]
    # every evaluation rolls out both starts' points, 3 rollouts each; the first is init's
    assert whole.summary["rollouts"] % 6 == 0 and whole.summary["rollouts"] > 6 * rows
    path = tmp_path / "c.npz"
    assert run(lbfgs_tuner(settings, X0), path, checkpoint_every=5, stop_after=7) is None
    resumed = run(lbfgs_tuner(settings, X0), path, checkpoint_every=5, resume=True)
    np.testing.assert_array_equal(resumed.z, whole.z)
    assert semantic(resumed.history) == semantic(whole.history)
    summary = {k: v for k, v in resumed.summary.items() if k != "compile_s"}
    assert summary == {k: whole.summary[k] for k in summary}


# ----------------------------------------------------------------------------- the real methods

#: The suite's tiny job (helpers.TINY: 20 steps of 1 ms) on two training and held-out scenarios,
#: a checkpoint after every step.
JOB = {
    **TINY,
    "training": {"batch": 2, "heldout_batch": 2},
    "optimizer": {"checkpoint_every": 1},
    "cmaes": {"popsize": 3},
}


def _interrupted_and_resumed(tmp_path: Path, method: str, steps: int):
    """The gain files of the uninterrupted run and of a run stopped after its first step (and
    checkpoint) and resumed through the command line (``--resume``), and that checkpoint."""
    from tuning import cli, config, tune

    cfg_path = tmp_path / "cfg.json"
    opt = {**JOB["optimizer"], "steps": steps, "method": method}
    cfg_path.write_text(json.dumps({**JOB, "optimizer": opt}))
    cfg = config.load(cfg_path)
    whole, out = tmp_path / "whole.json", tmp_path / "resumed.json"
    assert cli.main(["tune", "--config", str(cfg_path), "--out", str(whole)]) == 0
    assert tune.tune(cfg, out=out, stop_after=1) == {}
    with np.load(tune.checkpoint_path(out)) as data:
        saved = json.loads(str(data["meta"]))
    assert saved["method"] == method and len(saved["history"]) == 1
    assert cli.main(["tune", "--config", str(cfg_path), "--out", str(out), "--resume"]) == 0
    assert not tune.checkpoint_path(out).exists()
    return json.loads(whole.read_text()), json.loads(out.read_text()), saved


def _same_run(whole, resumed, saved):
    assert resumed["variables"] == whole["variables"]  # exactly: JSON floats round-trip
    assert resumed["gains"] == whole["gains"]
    rows = resumed["history"]["per_step"]
    assert semantic(rows) == semantic(whole["history"]["per_step"])
    assert rows[0] == saved["history"][0]  # kept from the checkpoint, wall time included
    summary = {k: v for k, v in resumed["history"].items()
               if k not in ("wall_s", "compile_s", "per_step")}  # fmt: skip
    assert summary == {k: v for k, v in whole["history"].items() if k in summary}
    assert resumed["heldout"]["tuned"] == whole["heldout"]["tuned"]


# the whole tune command twice (15 s); tests/test_contract.py resumes each method by default
@pytest.mark.slow
@pytest.mark.expensive
@pytest.mark.skipif(not HAVE_CMA, reason="the cma package is not installed")
def test_cmaes_stopped_after_its_first_checkpoint_and_resumed_gives_the_same_gains(tmp_path):
    """The strategy and its random generator are in the checkpoint: the resumed run draws what
    the uninterrupted one drew (before the driver, ``--method cmaes --resume`` started again)."""
    whole, resumed, saved = _interrupted_and_resumed(tmp_path, "cmaes", steps=9)
    # 18 rollouts, at most 6 a generation
    assert whole["history"]["generations"] >= 3
    assert resumed["history"]["generations"] == whole["history"]["generations"]
    _same_run(whole, resumed, saved)


# the whole tune command twice (15 s); tests/test_contract.py resumes each method by default
@pytest.mark.slow
@pytest.mark.expensive
def test_adam_stopped_after_its_first_checkpoint_and_resumed_gives_the_same_gains(tmp_path):
    whole, resumed, saved = _interrupted_and_resumed(tmp_path, "adam", steps=3)
    assert [r["step"] for r in resumed["history"]["per_step"]] == [1, 2, 3]
    _same_run(whole, resumed, saved)
