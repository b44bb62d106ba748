"""Tasks: waypoint and sampled references, step / ramp / trace disturbances (docs/tasks.md).

Each reference kind is checked against an independent formula (the min-jerk quintic written
here in numpy, scipy's cubic splines), the disturbance terms against numpy, and a rollout on a
task against a fixed-step loop over the closed-loop field evaluated at each time and against
scipy's solve_ivp.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import ROOT
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline

import dobjax
from dobjax import integrate
from dobjax import scenario as S  # noqa: N812
from dobjax.plants import two_link
from dobjax.sampling import sample_scenarios
from dobjax.simulation import closed_loop
from tuning import config, registry
from tuning.config import ConfigError

TIMES = np.array([0.0, 0.7, 1.5, 2.0])
POSITIONS = np.array([[0.0, 0.5], [1.0, 0.8], [1.0, 0.2], [-0.3, 0.5]])


def _eval(ref, ts):
    f = jax.jit(jax.vmap(lambda t: S.reference_at(ref, t)))
    r = f(jnp.asarray(ts))
    return np.asarray(r.q), np.asarray(r.dq), np.asarray(r.ddq)


def _min_jerk_numpy(times, positions, t):
    """The rest-to-rest quintic p_i + (p_{i+1} - p_i)(10 s^3 - 15 s^4 + 6 s^5), held outside."""
    q = np.empty((t.size, positions.shape[1]))
    dq, ddq = np.zeros_like(q), np.zeros_like(q)
    for j, tj in enumerate(t):
        if tj <= times[0]:
            q[j] = positions[0]
            continue
        if tj >= times[-1]:
            q[j] = positions[-1]
            continue
        i = np.searchsorted(times, tj, side="right") - 1
        h = times[i + 1] - times[i]
        s = (tj - times[i]) / h
        dp = positions[i + 1] - positions[i]
        q[j] = positions[i] + dp * (10 * s**3 - 15 * s**4 + 6 * s**5)
        dq[j] = dp * (30 * s**2 - 60 * s**3 + 30 * s**4) / h
        ddq[j] = dp * (60 * s - 180 * s**2 + 120 * s**3) / h**2
    return q, dq, ddq


def test_min_jerk_matches_the_quintic():
    ts = np.concatenate([np.linspace(-0.5, 2.5, 601), TIMES])
    ref = S.waypoints(TIMES, POSITIONS, profile="min_jerk")
    got = _eval(ref, ts)
    want = _min_jerk_numpy(TIMES, POSITIONS, ts)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=0, atol=1e-9)
    # at rest at every waypoint
    q, dq, ddq = _eval(ref, TIMES)
    np.testing.assert_allclose(q, POSITIONS, atol=1e-12)
    assert np.max(np.abs(dq)) < 1e-12 and np.max(np.abs(ddq)) < 1e-9


def _knot_jumps(ref):
    """max |left - right| of q, q', q'' over the interior knots: each segment's polynomial (its
    coefficients, in numpy) at its end against the next one's at its start."""
    t, c = np.asarray(ref.times), np.asarray(ref.coeffs)
    jumps = []
    for order in range(3):
        worst = 0.0
        for i in range(len(t) - 2):
            for a in range(c.shape[-1]):
                left = np.polyval(np.polyder(c[i, ::-1, a], order), t[i + 1] - t[i])
                right = np.polyval(np.polyder(c[i + 1, ::-1, a], order), 0.0)
                worst = max(worst, abs(left - right))
        jumps.append(worst)
    return jumps


def test_spline_waypoints_interpolate_are_c2_and_match_scipy():
    ref = S.waypoints(TIMES, POSITIONS, profile="spline")
    q, dq, _ = _eval(ref, TIMES)
    np.testing.assert_allclose(q, POSITIONS, atol=1e-12)  # interpolates
    assert np.max(np.abs(dq[[0, -1]])) < 1e-12  # starts and ends at rest
    assert np.max(np.abs(dq[1:-1])) > 0.1  # not at rest between
    assert max(_knot_jumps(ref)) < 1e-12, _knot_jumps(ref)
    cs = CubicSpline(TIMES, POSITIONS, bc_type="clamped")
    ts = np.linspace(0.0, 2.0, 301)
    for k, g in enumerate(_eval(ref, ts)):
        np.testing.assert_allclose(g, cs(ts, k), rtol=0, atol=1e-10)


def test_sampled_trajectory_is_c2_and_matches_scipy():
    t = np.linspace(0.0, 3.0, 31)
    q = np.stack([np.sin(2 * t), np.cos(t) + 0.1 * t**2], axis=1)
    ref = S.sampled(t, q)
    assert max(_knot_jumps(ref)) < 1e-12, _knot_jumps(ref)
    cs = CubicSpline(t, q, bc_type="natural")
    ts = np.linspace(0.0, 3.0, 457)
    for k, g in enumerate(_eval(ref, ts)):
        np.testing.assert_allclose(g, cs(ts, k), rtol=0, atol=1e-10)
    # held at the end values outside its times
    qo, dqo, ddqo = _eval(ref, np.array([-1.0, 4.0]))
    np.testing.assert_allclose(qo, q[[0, -1]], atol=1e-12)
    assert np.all(dqo == 0) and np.all(ddqo == 0)


@pytest.mark.expensive
def test_references_vmap_jit_and_grad():
    base = jnp.asarray(POSITIONS)
    batch = base[None] + jnp.linspace(-0.1, 0.1, 3)[:, None, None]
    refs = jax.vmap(lambda p: S.waypoints(TIMES, p, "spline"))(batch)
    r = jax.jit(jax.vmap(lambda rf: S.reference_at(rf, 1.1)))(refs)
    one = [S.reference_at(S.waypoints(TIMES, p, "spline"), 1.1).q for p in batch]
    np.testing.assert_allclose(r.q, np.stack(one), atol=1e-14)

    # grad in the waypoint times and positions, against central differences
    @jax.jit
    def f(times, pos):
        return jnp.sum(S.reference_at(S.waypoints(times, pos, "min_jerk"), 1.1).q ** 2)

    gt, gp = jax.grad(f, argnums=(0, 1))(jnp.asarray(TIMES), base)
    e = 1e-6
    for i in range(len(TIMES)):
        d = np.zeros(len(TIMES))
        d[i] = e
        fd = (f(TIMES + d, base) - f(TIMES - d, base)) / (2 * e)
        np.testing.assert_allclose(gt[i], fd, atol=1e-7)
    dpos = np.zeros_like(POSITIONS)
    dpos[1, 0] = e
    fd = (f(TIMES, base + dpos) - f(TIMES, base - dpos)) / (2 * e)
    np.testing.assert_allclose(gp[1, 0], fd, atol=1e-7)


def test_disturbance_terms_against_numpy():
    base = S.Disturbance(
        bias=jnp.array([0.5, -1.0]),
        amplitude=jnp.array([[1.0], [2.0]]),
        frequency=jnp.array([[1.0], [3.0]]),
        phase=jnp.array([[0.2], [0.0]]),
    )
    st = S.steps([0.6, 1.2], [[2.0, 1.0], [-1.0, 0.5]])
    rp = S.ramps([0.3], [0.8], [[1.5, -2.0]])
    tt = np.linspace(0.0, 2.0, 11)
    tv = np.stack([np.cos(tt), tt**2], axis=1)
    tr = S.trace(tt, tv)
    d = S.with_terms(base, st, rp, tr)
    ts = np.linspace(-0.5, 2.5, 301)
    got = np.asarray(jax.jit(jax.vmap(lambda t: S.disturbance_at(d, t)))(jnp.asarray(ts)))
    want = np.empty_like(got)
    for j, t in enumerate(ts):
        w = np.array([0.5, -1.0]) + np.array(
            [np.sin(2 * np.pi * t + 0.2), 2 * np.sin(2 * np.pi * 3 * t)]
        )
        w = w + (t >= 0.6) * np.array([2.0, 1.0]) + (t >= 1.2) * np.array([-1.0, 0.5])
        w = w + np.clip((t - 0.3) / 0.5, 0, 1) * np.array([1.5, -2.0])
        w = w + np.array([np.interp(t, tt, tv[:, 0]), np.interp(t, tt, tv[:, 1])])
        want[j] = w
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    # code reading a Disturbance's fields reads the sum's base
    assert d.bias is base.bias and d.phase is base.phase


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: S.waypoints([0.0, 1.0, 1.0], np.zeros((3, 2))), "times must increase"),
        (lambda: S.waypoints([0.0, 1.0], np.zeros((3, 2))), "shape"),
        (lambda: S.sampled([0.0, 1.0], [[np.nan], [1.0]]), "finite"),
        (lambda: S.sampled([0.0], [[1.0]]), "at least 2"),
        (lambda: S.waypoints([0.0, 1.0], np.zeros((2, 2)), "linear"), "profile"),
        (lambda: S.ramps([1.0], [1.0], [[1.0]]), "end after"),
    ],
)
def test_bad_input_one_line(make, message):
    with pytest.raises(ValueError, match=message) as e:
        make()
    assert "\n" not in str(e.value)


def _task_scenario(smooth: bool):
    sc = two_link.scenario()
    t = np.array([0.0, 0.6, 1.0, 1.4])
    p = np.array([[-0.8, 1.0], [-0.2, 0.6], [-0.2, 0.6], [-0.8, 1.0]])
    ref = S.waypoints(t, p, "min_jerk")
    terms = (S.ramps([0.2], [0.5], [[1.5, 0.8]]),)
    if not smooth:
        terms += (S.steps([0.6], [[2.0, 1.0]]), S.trace([0.0, 0.7, 1.5], [[0, 0], [1, -1], [0, 0]]))
    return sc._replace(reference=ref, disturbance=S.with_terms(sc.disturbance, *terms))


@pytest.mark.expensive
def test_rollout_on_a_task_matches_a_loop_and_solve_ivp():
    horizon, dt = 1.5, 1e-3
    ctl = registry.controller("dob", plant="two_link")
    gains = registry.paper_gains("dob", "two_link")
    loop = dobjax.ClosedLoop(ctl, two_link.PLANT)
    run = jax.jit(lambda sc: dobjax.simulate(loop, gains, sc, horizon=horizon, dt=dt))
    n = round(horizon / dt)

    def fixed_step(sc):
        f = closed_loop(ctl, gains, sc, plant=two_link.PLANT)
        x0 = S.initial_state(sc)
        y0 = (x0, ctl.init(gains, 0.0, x0, S.reference_at(sc.reference, 0.0)))
        step = integrate.INTEGRATORS["rk4"]
        return jax.lax.fori_loop(0, n, lambda k, y: step(f, k * dt, y, dt)[0], y0)

    for smooth in (True, False):
        sc = _task_scenario(smooth)
        traj = run(sc)
        assert not bool(traj.diverged)
        x_loop, _ = jax.jit(fixed_step)(sc)
        np.testing.assert_allclose(traj.x[-1], x_loop, rtol=0, atol=1e-10)
        # the recorded reference is the task's
        r = jax.vmap(S.reference_at, in_axes=(None, 0))(sc.reference, traj.t)
        np.testing.assert_allclose(traj.reference.q, r.q, atol=1e-12)
        np.testing.assert_allclose(traj.reference.ddq, r.ddq, atol=1e-9)

    # the smooth task against an adaptive solver on the same field
    sc = _task_scenario(True)
    f = closed_loop(ctl, gains, sc, plant=two_link.PLANT)
    x0 = S.initial_state(sc)
    y0 = (x0, ctl.init(gains, 0.0, x0, S.reference_at(sc.reference, 0.0)))
    flat, unravel = jax.flatten_util.ravel_pytree(y0)
    field = jax.jit(lambda t, y: jax.flatten_util.ravel_pytree(f.dynamics(t, unravel(y)))[0])
    sol = solve_ivp(
        lambda t, y: np.asarray(field(t, y)), (0.0, horizon), np.asarray(flat),
        method="DOP853", rtol=1e-11, atol=1e-11,
    )  # fmt: skip
    x_ivp = unravel(jnp.asarray(sol.y[:, -1]))[0]
    traj = run(sc)
    np.testing.assert_allclose(traj.x[-1], x_ivp, rtol=0, atol=1e-8)


# ----------------------------------------------------------------------------- the config's task

WAYPOINTS = {
    "kind": "waypoints",
    "profile": "min_jerk",
    "times": [0.0, 1.0, 2.0],
    "positions": [[0.0, 0.5], [1.0, 0.8], [0.0, 0.5]],
}
STEPS = {"kind": "steps", "times": [0.6], "values": [[2.0, 1.0]]}
TASK = {"plant": "two_link", "simulation": {"horizon": 2.0}}


def _task(reference=WAYPOINTS, disturbance=STEPS, **more):
    return {**TASK, "task": {"reference": reference, "disturbance": disturbance}, **more}


def _error(overrides) -> str:
    with pytest.raises(ConfigError) as e:
        config.load(None, overrides)
    msg = str(e.value)
    assert msg and "\n" not in msg, repr(msg)
    return msg


def test_the_issues_task_loads_and_builds_the_scenario():
    cfg = config.load(None, _task())
    dist = config.distribution(cfg)
    want = S.waypoints(np.array(WAYPOINTS["times"]), np.array(WAYPOINTS["positions"]))
    np.testing.assert_array_equal(dist.centre.reference.coeffs, want.coeffs)
    (term,) = dist.centre.disturbance.terms
    np.testing.assert_array_equal(term.values, [[2.0, 1.0]])
    # the task's disturbance adds to the plant's sinusoids, which stay
    base = two_link.scenario().disturbance
    np.testing.assert_array_equal(dist.centre.disturbance.amplitude, base.amplitude)
    # the config loads back from its JSON form
    assert config.load(None, cfg.to_dict()) == cfg


def test_the_default_task_is_the_sinusoid_and_changes_no_draw():
    cfg = config.load(None, {"plant": "two_link"})
    assert cfg.to_dict()["task"] == {"reference": {"kind": "sinusoid"}, "disturbance": None}
    dist = config.distribution(cfg)
    assert dist.task.waypoints is None and isinstance(dist.centre.reference, S.Reference)
    assert isinstance(dist.centre.disturbance, S.Disturbance)


def test_pick_and_place_config_round_trips():
    path = ROOT / "configs" / "pick_and_place.json"
    cfg = config.load(path)
    assert cfg.task.reference["kind"] == "waypoints"
    assert config.load(None, json.loads(json.dumps(cfg.to_dict()))) == cfg


@pytest.mark.parametrize(
    "overrides, message",
    [
        (_task({**WAYPOINTS, "times": [0.0, 1.0, 1.0]}), r"'task.reference.times' must increase"),
        (
            _task({**WAYPOINTS, "positions": [[0.0, 0.5], [1.0, 0.8], [0.0, 0.5, 1.0]]}),
            r"'task.reference.positions\[2\]' must have one value per axis of the plant \(2\)",
        ),
        (
            _task({**WAYPOINTS, "positions": [[0.0, 0.5], [1.0, 0.8]]}),
            r"'task.reference.positions' must be a list of 3 rows",
        ),
        (_task({**WAYPOINTS, "profile": "linear"}), r"'task.reference.profile' must be one of"),
        (_task({"kind": "bezier"}), r"'task.reference.kind' must be one of"),
        (_task({**WAYPOINTS, "speed": 1}), r"unknown config key 'task.reference.speed'"),
        (_task(disturbance={**STEPS, "values": [[2.0]]}), r"'task.disturbance.values\[0\]'"),
        (
            _task(
                disturbance=[
                    STEPS,
                    {"kind": "ramps", "start": [1.0], "end": [0.5], "values": [[1.0, 1.0]]},
                ]
            ),
            r"'task.disturbance\[1\].end\[0\]' = 0.5 must be after its start 1",
        ),
        (
            {**_task(), "simulation": {"horizon": 1.5}},
            r"'simulation.horizon' = 1.5 s does not cover the task, which runs to t = 2 s",
        ),
        (
            _task(distribution={"task": {"step_time": [0.0, 1.5]}}),
            r"does not cover the task, which runs to t = 2.1 s",
        ),
        (
            _task(distribution={"task": {"waypoint_time": [-0.6, 0.6]}}),
            r"'distribution.task.waypoint_time' = \[-0.6, 0.6\] can reorder the waypoints",
        ),
        (
            _task({"kind": "sinusoid"}, distribution={"task": {"waypoint_position": [0, 0.1]}}),
            r"'task.reference' has none",
        ),
        (_task(disturbance=None, distribution={"task": {"step_value_scale": 2}}), r"has none"),
    ],
)
def test_task_errors_are_one_line(overrides, message):
    assert re.search(message, _error(overrides)), _error(overrides)


def _write(path, text):
    path.write_text(text)
    return str(path)


def test_sample_files_csv_and_json(tmp_path):
    t = np.linspace(0.0, 2.0, 9)
    q = np.stack([np.sin(t), np.cos(t)], axis=1)
    rows = "".join(
        f"{float(a)!r},{float(b)!r},{float(c)!r}\n" for a, b, c in zip(t, *q.T, strict=True)
    )
    csv = _write(tmp_path / "q.csv", "t,q1,q2\n" + rows)
    js = _write(tmp_path / "q.json", json.dumps({"times": t.tolist(), "values": q.tolist()}))
    want = S.sampled(t, q)
    for f in (csv, js):
        cfg = config.load(None, _task({"kind": "samples", "file": f}, None))
        np.testing.assert_array_equal(config.distribution(cfg).centre.reference.coeffs, want.coeffs)
    d = config.load(None, _task(WAYPOINTS, {"kind": "samples", "file": js}))
    (term,) = config.distribution(d).centre.disturbance.terms
    np.testing.assert_array_equal(term.values, q)


@pytest.mark.parametrize(
    "text, message",
    [
        ("0,0,0\n0.5,nan,0\n1,0,0\n1.5,0,0\n", "line 2 has a NaN or infinite value"),
        ("t,a,b\n0,0,0\n0.5,0,inf\n1,0,0\n1.5,0,0\n", "line 3 has a NaN or infinite value"),
        ("0,0,0\n0.5,0,0\n1,0,-Infinity\n1.5,0,0\n", "line 3 has a NaN or infinite value"),
        ("0,0,0\n1,0,0\n2,0,0\n", "has 3 samples, too few: at least 4"),
        ("0,0,0\n1,0,0\n0.5,0,0\n2,0,0\n", r"times must increase, but line 3 \(t = 0.5\)"),
        ("t,a,b\n\n0,0,0\n1,0,0\n1,0,0\n2,0,0\n", r"but line 5 \(t = 1\) follows t = 1"),
        ("0,0,0\n1,0\n2,0,0\n3,0,0\n", "line 2 has 2 columns, expected 3"),
        ("0,0,0,0\n1,0,0,0\n2,0,0,0\n3,0,0,0\n", "has 4 columns, expected 3"),
        ("t,a,b\n0,0,0\nx,0,0\n", "line 3 is not numbers"),
    ],
)
def test_sample_file_errors_are_one_line(tmp_path, text, message):
    f = _write(tmp_path / "bad.csv", text)
    msg = _error(_task({"kind": "samples", "file": f}, None))
    assert re.search(message, msg) and "task.reference.file" in msg, msg


def test_a_missing_sample_file_is_one_line(tmp_path):
    msg = _error(_task({"kind": "samples", "file": str(tmp_path / "none.csv")}))
    assert "none.csv' does not exist" in msg and "task.reference.file" in msg, msg


@pytest.mark.parametrize(
    "doc, message",
    [
        (
            {"times": [0, 1, 2, 3], "values": [[0, 0], [0, 0], [0], [0, 0]]},
            r"values\[2\] must have 2",
        ),
        (
            {"times": [0, 1, 2, 3], "values": [[0, 0], [0, "a"], [0, 0], [0, 0]]},
            r"values\[1\] must be",
        ),
        ({"times": [0, 1, True, 3], "values": [[0, 0]] * 4}, r"times\[2\] must be a number"),
        ({"times": [0, 1, 2, 1], "values": [[0, 0]] * 4}, r"but sample 3 \(times\[3\]\) \(t = 1\)"),
        ({"times": [0, 1, 2], "values": [[0, 0]] * 4}, "the same length"),
        ({"times": [0, 1, 2, 3]}, "must be a JSON object"),
    ],
)
def test_json_sample_file_errors_name_the_sample(tmp_path, doc, message):
    f = _write(tmp_path / "bad.json", json.dumps(doc))
    msg = _error(_task({"kind": "samples", "file": f}, None))
    assert re.search(message, msg) and "task.reference.file" in msg, msg


def test_json_sample_files_with_nan_and_overflow(tmp_path):
    nan = '{"times": [0, 1, 2, 3], "values": [[0, 0], [0, 0], [NaN, 0], [0, 0]]}'
    msg = _error(_task({"kind": "samples", "file": _write(tmp_path / "n.json", nan)}, None))
    assert "sample 2 (times[2], values[2]) is NaN or infinite" in msg, msg
    big = '{"times": [0, 1, 2, 3], "values": [[0, 0], [0, 1e999], [0, 0], [0, 0]]}'
    msg = _error(_task({"kind": "samples", "file": _write(tmp_path / "b.json", big)}, None))
    assert "sample 1 (times[1], values[1]) is NaN or infinite" in msg, msg
    huge = '{"times": [0, 1, 2, 3], "values": [[0, 0], [0, 1' + "0" * 5000 + "], [0, 0], [0, 0]]}"
    msg = _error(_task({"kind": "samples", "file": _write(tmp_path / "h.json", huge)}, None))
    assert "not usable JSON" in msg, msg


def _sample_file_error(path) -> str:
    msg = _error(_task({"kind": "samples", "file": str(path)}, None))
    assert "config key 'task.reference.file'" in msg, msg
    return msg


def test_binary_and_non_utf8_sample_files(tmp_path):
    zeros = tmp_path / "zeros.csv"
    zeros.write_bytes(b"0,0,0\n" + b"\x00" * 100)
    assert "is binary, not text" in _sample_file_error(zeros)
    latin = tmp_path / "latin.csv"
    latin.write_bytes("t,\xe9,b\n0,0,0\n".encode("latin-1"))
    assert "is not UTF-8 text" in _sample_file_error(latin)
    assert "is a folder, not a file" in _sample_file_error(tmp_path)


def test_unbounded_sample_files_are_refused_without_reading(tmp_path, monkeypatch):
    """/dev/zero and a FIFO (no writer: reading it would wait for ever) are refused by their
    kind, a huge (sparse) file by its size, all before a byte is read."""
    import os

    from tuning import io

    if Path("/dev/zero").exists():
        assert "is not a regular file" in _sample_file_error("/dev/zero")
    if hasattr(os, "mkfifo"):
        fifo = tmp_path / "samples.csv"
        os.mkfifo(fifo)
        assert "is not a regular file" in _sample_file_error(fifo)
    huge = tmp_path / "huge.csv"
    with open(huge, "wb") as f:
        f.truncate(2**40)  # a terabyte, sparse: nothing is written
    msg = _sample_file_error(huge)
    assert f"is {2**40} bytes, larger than the {io.MAX_INPUT_BYTES} allowed" in msg, msg
    monkeypatch.setattr(io, "MAX_INPUT_BYTES", 64)
    small = _write(tmp_path / "s.csv", "".join(f"{i},0,0\n" for i in range(20)))
    assert "larger than the 64 allowed" in _sample_file_error(small)


def test_too_many_samples(tmp_path, monkeypatch):
    from tuning import tasks

    monkeypatch.setattr(tasks, "MAX_SAMPLES", 5)
    f = _write(tmp_path / "many.csv", "".join(f"{i},0,0\n" for i in range(10)))
    assert "at most 5 samples" in _sample_file_error(f)
    f = _write(
        tmp_path / "many.json", json.dumps({"times": list(range(6)), "values": [[0, 0]] * 6})
    )
    assert "too many: at most 5" in _sample_file_error(f)


@pytest.mark.parametrize(
    "disturbance, message",
    [
        ({"kind": "steps", "times": [0.6, 0.3], "values": [[1, 1], [2, 2]]},
         r"'task.disturbance.times' must increase, but task.disturbance.times\[1\] = 0.3 "
         r"follows 0.6"),
        ([STEPS, {"kind": "steps", "times": [0.5, 0.5], "values": [[1, 1], [2, 2]]}],
         r"'task.disturbance\[1\].times' must increase, but "
         r"task.disturbance\[1\].times\[1\] = 0.5"),
        ({"kind": "ramps", "start": [0.6, 0.2], "end": [0.8, 0.4], "values": [[1, 1], [2, 2]]},
         r"'task.disturbance.start' must increase, but task.disturbance.start\[1\] = 0.2"),
    ],
)  # fmt: skip
def test_step_and_ramp_times_must_increase(disturbance, message):
    assert re.search(message, _error(_task(disturbance=disturbance))), _error(
        _task(disturbance=disturbance)
    )


def test_waypoints_that_overflow_the_reference_are_refused():
    ref = {**WAYPOINTS, "times": [0.0, 1e-70, 2.0]}
    msg = _error(_task(ref, None))
    assert "config key 'task.reference' gives a reference that is not finite" in msg, msg
    ref = {**WAYPOINTS, "times": [0.0, 1e-3, 2.0], "positions": [[0.0, 0.5], [1e300, 0.8],
           [0.0, 0.5]]}  # fmt: skip
    assert "not finite" in _error(_task(ref, None))


# ----------------------------------------------------------------------------- the valid region


def _region_error(overrides) -> str:
    with pytest.raises(ConfigError) as e:  # loading a config checks its task (config.validate)
        config.load(None, overrides)
    msg = str(e.value)
    assert "\n" not in msg, msg
    return msg


ARM_THROUGH_ZERO = {
    "simulation": {"horizon": 2.0},
    "task": {"reference": {"kind": "waypoints", "times": [0.0, 1.0, 2.0],
                           "positions": [[3.0, 1.0], [3.0, -0.5], [3.0, 1.0]]}},
}  # fmt: skip


def test_a_reference_through_the_arms_zero_length_is_refused_naming_axis_and_time():
    msg = _region_error(ARM_THROUGH_ZERO)
    assert msg.startswith("config key 'task.reference' leaves the valid region of plant 'arm'"), msg
    t = float(re.search(r"at t = ([0-9.e-]+) s", msg).group(1))
    # min-jerk from 1 to -0.5 over [0, 1]: l = 1e-3 (the arm's bound) at s where 1 - 1.5 h(s) = 1e-3
    from scipy.optimize import brentq

    s = brentq(lambda s: 1 - 1.5 * (10 * s**3 - 15 * s**4 + 6 * s**5) - 1e-3, 0, 1)
    assert s <= t <= s + 1 / 32 + 1e-12, (s, t)  # the first point of the grid past it
    assert "axis 'l' (q = " in msg and "axis 'phi'" not in msg, msg
    # inside the region, and the sinusoid: nothing to refuse
    from tuning import tasks

    ok = {**ARM_THROUGH_ZERO, "task": {"reference": {**ARM_THROUGH_ZERO["task"]["reference"],
          "positions": [[3.0, 1.0], [3.0, 0.5], [3.0, 1.0]]}}}  # fmt: skip
    tasks.check_config(config.load(None, ok), ConfigError)
    tasks.check_config(config.load(None, {}), ConfigError)


def test_the_jitter_of_waypoint_positions_is_inside_the_check():
    from tuning import tasks

    near = {"simulation": {"horizon": 2.0}, "task": {"reference": {
        "kind": "waypoints", "times": [0.0, 1.0, 2.0],
        "positions": [[3.0, 1.0], [3.0, 0.05], [3.0, 1.0]]}}}  # fmt: skip
    tasks.check_config(config.load(None, near), ConfigError)
    msg = _region_error({**near, "distribution": {"task": {"waypoint_position": [-0.1, 0.1]}}})
    assert "with every position moved by -0.1 (the jitter)" in msg and "axis 'l'" in msg, msg


def test_a_sampled_reference_beyond_the_two_link_arms_speed_is_refused(tmp_path):
    t = np.linspace(0.0, 1.0, 11)
    q2 = np.where(t >= 0.5, 2e3, 0.0)  # a jump of 2000 rad in 0.1 s: |q'| beyond 1e4 rad/s
    f = _write(tmp_path / "jump.csv", "".join(f"{a!r},0.0,{b!r}\n" for a, b in zip(t.tolist(),
               q2.tolist(), strict=True)))  # fmt: skip
    msg = _region_error({**TASK, "simulation": {"horizon": 1.0},
                         "task": {"reference": {"kind": "samples", "file": f}}})  # fmt: skip
    assert msg.startswith(f"sample file {f!r} (config key 'task.reference.file') leaves"), msg
    assert "plant 'two_link'" in msg and "axis 'q2'" in msg and "axis 'q1'" not in msg, msg


def test_the_region_is_any_plants_out_of_range():
    """A plant of the user's: its own out_of_range is the region (here |q1| < 1, q2 free)."""
    from dobjax.plants import make_plant
    from tuning import tasks

    plant = make_plant("box", 2, lambda p, x, u, d: x, lambda p, x, v: v, axes=("a", "b"),
                       out_of_range=lambda x: jnp.abs(x[0]) >= 1.0)  # fmt: skip
    spec = tasks.Waypoints((0.0, 0.3, 2.0), ((0.0, 5.0), (0.99, -5.0), (0.0, 5.0)), "min_jerk")
    tasks.check_region(plant, spec, "ok", ConfigError)
    over = spec._replace(profile="spline")  # the spline overshoots to 1.81 after 0.3 s
    want = r"^over leaves the valid region of plant 'box' at t = [0-9.]+ s: axis 'a' \(q = 1\."
    with pytest.raises(ConfigError, match=want):
        tasks.check_region(plant, over, "over", ConfigError)


@pytest.mark.expensive  # reads the URDF robot (seconds)
def test_a_reference_beyond_a_urdf_joint_limit_is_refused():
    urdf = {
        "plant": {"urdf": str(ROOT / "robots" / "planar3.urdf")},
        "simulation": {"horizon": 4.0},
    }
    # slow enough to stay within the elbow's 4 rad/s: min-jerk peaks at 1.875 * 2.7 / 2 rad/s
    ref = {"kind": "waypoints", "times": [0.0, 2.0, 4.0],
           "positions": [[0.0, 0.0, 0.0], [0.0, 2.7, 0.0], [0.0, 0.0, 0.0]]}  # fmt: skip
    msg = _region_error({**urdf, "task": {"reference": ref}})
    assert "axis 'elbow' (q = 2.6" in msg and "shoulder" not in msg, msg


@pytest.mark.expensive
def test_the_distribution_jitters_the_task():
    cfg = config.load(None, _task(distribution={"task": {
        "waypoint_time": [-0.1, 0.1], "waypoint_position": [-0.2, 0.2],
        "step_time": [-0.05, 0.05], "step_value_scale": [0.5, 1.5]}},
        simulation={"horizon": 2.5}))  # fmt: skip
    b = sample_scenarios(config.distribution(cfg), jax.random.PRNGKey(3), 16)
    t = np.asarray(b.reference.times)
    assert np.all(t[:, 0] == 0.0)
    dt = t[:, 1:] - np.array(WAYPOINTS["times"])[1:]
    assert np.all(np.abs(dt) <= 0.1) and np.std(dt) > 0.02
    q0 = np.asarray(jax.vmap(S.reference_at, (0, None))(b.reference, 0.0).q)
    dp = q0 - np.array(WAYPOINTS["positions"][0])
    assert np.all(np.abs(dp) <= 0.2) and np.std(dp) > 0.05
    (steps,) = b.disturbance.terms
    assert np.all(np.abs(np.asarray(steps.times) - 0.6) <= 0.05)
    scale = np.asarray(steps.values) / np.array([[2.0, 1.0]])
    assert np.all((scale >= 0.5) & (scale <= 1.5)) and np.std(scale) > 0.1
    # the other draws are those of the same distribution without a task
    plain = sample_scenarios(
        config.distribution(config.load(None, TASK)), jax.random.PRNGKey(3), 16
    )
    np.testing.assert_array_equal(b.params.m1, plain.params.m1)
    np.testing.assert_array_equal(b.disturbance.phase, plain.disturbance.phase)


def test_the_worst_case_box_keeps_the_task_at_its_nominal_values():
    from dobjax.sampling import sample_units, scenario_at

    dist = config.distribution(config.load(None, _task()))
    u = jax.tree.map(lambda a: a[0], sample_units(dist, jax.random.PRNGKey(0), 1))
    sc = scenario_at(dist, u)
    assert sc.reference is dist.centre.reference
    (term,) = sc.disturbance.terms
    np.testing.assert_array_equal(term.times, [0.6])
    d = S.disturbance_at(sc.disturbance, 1.0) - S.disturbance_at(sc.disturbance.base, 1.0)
    np.testing.assert_allclose(d, [2.0, 1.0], atol=1e-12)


def _arm_gain_file(tmp_path, task, name="tuned_on_task.json"):
    doc = json.loads((ROOT / "results" / "tuned_dob.json").read_text())
    doc["config"] = config.load(None, {**doc["config"], "task": task}).to_dict()
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return str(path), doc


ARM_TASK = {
    "reference": {"kind": "waypoints", "times": [0.0, 0.5, 1.0],
                  "positions": [[3.0, 1.0], [3.5, 1.1], [3.0, 1.0]]},
    "disturbance": {"kind": "steps", "times": [0.4], "values": [[5.0, 2.0]]},
}  # fmt: skip


def test_reproduce_gains_takes_the_files_task(tmp_path, capsys):
    from dobjax import paper
    from tuning import cli, reproduce

    path, doc = _arm_gain_file(tmp_path, ARM_TASK)
    sc = reproduce.gain_file_scenario(doc, path, 1.0, ValueError)
    assert isinstance(sc.reference, S.Piecewise)
    np.testing.assert_allclose(S.reference_at(sc.reference, 0.5).q, [3.5, 1.1], atol=1e-12)
    np.testing.assert_array_equal(sc.disturbance.bias, paper.scenario().disturbance.bias)
    plain, plain_doc = _arm_gain_file(
        tmp_path, {"reference": {"kind": "sinusoid"}, "disturbance": None}, "plain.json"
    )
    assert reproduce.gain_file_scenario(plain_doc, plain, 1.0, ValueError) is None
    # a horizon short of the task: one line, nothing written
    out = tmp_path / "out"
    args = ["reproduce", "--gains", path, "--horizon", "0.8", "--out", str(out)]
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "does not cover the task" in err and "t = 1 s" in err, err
    assert not out.exists()
