"""A URDF robot as the commands' plant: ``"plant": {"urdf": path}`` in a config
(tuning.urdf.plant_spec through tuning.plants.get and the schema), its scalar parameters and
their map onto the chain's (masses, damping, the payload), its default scenario and
distribution, the per-joint start gains from the nominal mass matrix (tuning.registry), the
one-line refusals, and the shipped example's gain file."""

from __future__ import annotations

import contextlib
import io
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dobjax.plants import rigid_body
from dobjax.sampling import Range
from tuning import cli, config, gainset, plants, registry, urdf
from tuning.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
PLANAR3 = ROOT / "robots" / "planar3.urdf"
REF = {"urdf": str(PLANAR3)}


def spec():
    return plants.get(REF)


def test_the_config_takes_a_urdf_plant_with_its_defaults():
    cfg = config.load(overrides={"plant": REF})
    # the record: the path as written and every option resolved from the file
    rec = cfg.to_dict()["plant"]
    assert rec["urdf"] == REF["urdf"] and rec["joints"] == ["shoulder", "elbow", "wrist"]
    assert rec["tool"] == "tool_flange" and rec["lock"] == {}
    s = spec()
    assert s.name == "planar3" and s.axes == ("shoulder", "elbow", "wrist")
    assert type(s.nominal)._fields == ("m1", "m2", "m3", "f1", "f2", "f3", "payload")
    # the file's masses (the wrist body carries the 0.5 kg flange) and damping, and the
    # payload's mid-range: the model the controllers are designed on
    assert tuple(s.nominal) == (5.0, 3.0, 1.5, 1.0, 0.6, 0.3, 1.1875)
    d = config.distribution(cfg).params
    assert d.m1 == Range(4.0, 6.0) and d.m3 == Range(1.2, 1.8)
    # the payload: a quarter of the 9.5 kg the joints move, stated where no plant.payload is
    assert d.f2 == Range(0.48, 0.72) and d.payload == Range(0.0, 2.375)
    assert cfg.actuator.limit == (200.0, 100.0, 30.0)  # the file's effort limits
    assert cfg.objective.error_weights == (1.0, 1.0, 1.0)
    # the recorded config loads back as the same config
    assert config.load(None, cfg.to_dict()) == cfg


def test_the_spec_is_built_once_per_file_version(tmp_path):
    path = tmp_path / "arm.urdf"
    path.write_text(PLANAR3.read_text())
    a = plants.get({"urdf": str(path)})
    assert plants.get({"urdf": str(path)}) is a
    st = path.stat()
    path.write_text(PLANAR3.read_text().replace('value="3.0"', 'value="3.5"'))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    b = plants.get({"urdf": str(path)})
    assert b is not a and b.nominal.m2 == 3.5


@pytest.mark.expensive  # compiles the URDF plant's programs (2.4 s)
def test_scalar_parameters_give_the_chain_parameters():
    s, u = spec(), spec().plant
    chain, _ = urdf.read_chain(PLANAR3)
    assert plants.get(REF) is s  # cached
    model = urdf.UrdfPlant(PLANAR3, chain, "planar3", urdf.reduce(urdf.read_model(PLANAR3)).tip)
    rp = model.rigid(s.nominal._replace(payload=0.0))  # the file's values
    for got, want in zip(rp, chain.params, strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
    # heavier bodies keep their centres of mass and scale their inertias; the payload is a
    # point mass at the tool frame (0.3 m along the wrist link), merged by the parallel axes
    p = s.nominal._replace(m1=6.0, m3=1.2, f2=0.7, payload=0.4)
    rp = model.rigid(p)
    np.testing.assert_allclose(rp.inertia[0], chain.params.inertia[0] * 1.2, rtol=1e-14)
    np.testing.assert_allclose(rp.damping, [1.0, 0.7, 0.3], rtol=0)
    scaled = chain.params.inertia[2] * (1.2 / 1.5)
    parts = [
        (1.2, np.asarray(chain.params.com[2]), scaled),
        (0.4, np.array([0.3, 0, 0]), 0 * scaled),
    ]
    m, c, inertia = urdf._merge(parts)
    np.testing.assert_allclose([rp.mass[2], *rp.com[2]], [m, *c], rtol=1e-14)
    np.testing.assert_allclose(rp.inertia[2], inertia, rtol=1e-13, atol=1e-16)
    assert u.dof == 3  # the plant takes the scalar parameters
    x = jnp.array([0.3, 0.1, -0.5, 0.2, 0.8, -0.1])
    acc = u.dynamics(p, x, jnp.ones(3), jnp.zeros(3))
    want = rigid_body.forward(chain, rp, x[0::2], x[1::2], jnp.ones(3), jnp.zeros(3))
    np.testing.assert_allclose(acc[1::2], want, rtol=1e-12)


def test_mass_and_bias_are_mass_matrix_and_bias():
    chain, _ = urdf.read_chain(PLANAR3)
    q, qd = jnp.array([0.3, -0.5, 0.8]), jnp.array([0.4, -1.0, 2.0])
    m, h = rigid_body.mass_and_bias(chain, chain.params, q, qd)
    np.testing.assert_allclose(m, rigid_body.mass_matrix(chain, chain.params, q), atol=1e-14)
    np.testing.assert_allclose(h, rigid_body.bias(chain, chain.params, q, qd), atol=1e-13)


@pytest.mark.expensive  # compiles the URDF plant's programs (3.1 s)
def test_gradient_wrt_the_scalar_parameters_matches_finite_differences():
    u = spec().plant
    x = jnp.array([0.3, 0.1, -0.5, 0.2, 0.8, -0.1])
    p0 = spec().nominal._replace(payload=0.3)

    @jax.jit
    def f(v):  # masses, damping and payload as one vector
        return jnp.sum(u.dynamics(type(p0)(*v), x, jnp.array([40.0, 10.0, 2.0]), jnp.zeros(3)))

    v0 = jnp.asarray(tuple(p0), dtype=jnp.float64)
    g = jax.jit(jax.grad(f))(v0)
    h = 1e-6
    fd = [(f(v0.at[i].add(h)) - f(v0.at[i].add(-h))) / (2 * h) for i in range(v0.size)]
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)
    assert np.all(np.abs(np.asarray(g)[[0, 2, 6]]) > 1e-3)  # the masses and payload matter


def test_default_scenario_is_the_distribution_centre():
    s = spec()
    sc = s.scenario()
    ref = sc.reference
    np.testing.assert_allclose(ref.offset, 0.0)  # the middle of the symmetric limits
    # 0.5 rad, or a peak speed of half the joint's limit (the shoulder's 3 rad/s at 0.5 Hz)
    np.testing.assert_allclose(ref.amplitude, [0.5 * 3 / np.pi, 0.5, 0.5], rtol=1e-14)
    np.testing.assert_allclose(ref.phase, [0.0, np.pi / 2, np.pi])
    assert float(sc.params.payload) == pytest.approx(1.1875)  # half the payload's range
    amp = np.asarray(sc.disturbance.amplitude)
    assert amp.shape == (3, 3) and np.all(amp[:, 1] == 4 * amp[:, 2]) and np.all(amp > 0)
    # no common bias: each joint's constant load is a harmonic at 0 Hz of 10% of its own torque
    # scale (half the 1 Hz harmonic's), a sin(phase), zero at the centre's phase 0
    assert s.distribution["bias"] == 0.0
    np.testing.assert_allclose(sc.disturbance.frequency[:, 0], 0.0)
    np.testing.assert_allclose(amp[:, 0], 0.5 * amp[:, 1], rtol=1e-14)
    np.testing.assert_allclose(sc.disturbance.phase, 0.0)


def test_start_gains_scale_with_the_nominal_inertia():
    s = spec()
    m = np.asarray(s.inertia)
    assert m[0] > m[1] > m[2] > 0  # the shoulder carries the arm
    r = registry.start_bandwidth(s)
    np.testing.assert_allclose(r, np.minimum((m[0] / m) ** 0.25, registry.MAX_BANDWIDTH))
    assert r[0] == 1.0 and r[2] > r[1] > 1.0
    k = np.asarray(registry.paper_gains("computed_torque", REF).k)
    np.testing.assert_allclose(k, [v for f in r for v in (28 * f, 400 * f * f)])
    dob = registry.paper_gains("dob", REF)
    np.testing.assert_allclose(dob.k, k)
    # observer poles scaled: (s + 6 r)(s + 8 r) = s^2 + 14 r s + 48 r^2
    np.testing.assert_allclose(np.asarray(dob.observer)[:, 0], 48 * np.square(r), rtol=1e-12)
    assert np.all(np.isfinite(np.asarray(dob.K_o)))
    # a plant without inertias keeps the paper's design on every axis
    assert registry.start_bandwidth(plants.get("two_link")) == (1.0, 1.0)
    assert not registry.available("adaptive", REF)


@pytest.mark.slow  # 11 s compiling the batched rollout: in .ci/run's -m slow step
def test_a_batched_rollout_with_traced_gains_compiles_and_runs():
    """The held-out metrics' program: gains as an argument, vmapped over scenarios (under
    dobjax tune, with the 3 x 3 products written as ``@`` in the bodies' scan, XLA's CPU
    compiler aborted the process on it; this test's XLA options do not reproduce that)."""
    from dobjax.simulation import ClosedLoop, SaveSummary, simulate

    s = spec()
    loop = ClosedLoop(registry.controller("dob", plant=REF), s.plant)
    batch = jax.tree.map(lambda a: jnp.stack([a] * 4), s.scenario())

    @jax.jit
    def run(gains, scenarios):
        one = lambda sc: simulate(loop, gains, sc, horizon=0.05, dt=1e-3, record=SaveSummary())  # noqa: E731
        return jax.vmap(one)(scenarios).sq_error

    err = np.asarray(run(registry.paper_gains("dob", REF), batch))
    assert err.shape == (4, 3) and np.all(np.isfinite(err)) and np.all(err >= 0)


@pytest.mark.parametrize(
    "plant, message",
    [
        ({"urdf": "no/such/robot.urdf"}, "no URDF file at 'no/such/robot.urdf'"),
        ({"urdf": 3}, "config key 'plant.urdf' must be the path of a URDF file"),
        ({"urdf": str(PLANAR3), "joints": []}, "config key 'plant.joints' must be a non-empty"),
        ({"urdf": str(PLANAR3), "speed": 1}, "unknown config key 'plant.speed'"),
        ({"file": "x"}, "unknown config key 'plant.file'"),
    ],
)
def test_bad_urdf_plant_is_one_line(plant, message):
    with pytest.raises(UserError) as e:
        config.load(overrides={"plant": plant})
    msg = str(e.value)
    assert "\n" not in msg and message in msg


def test_the_command_line_refuses_a_bad_urdf_in_one_line(tmp_path):
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'/></robot>")
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"plant": {"urdf": str(bad)}}))
    out = tmp_path / "gains.json"
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli.main(["tune", "--config", str(cfg), "--out", str(out)])
    assert code == 2 and not out.exists()
    lines = err.getvalue().strip().splitlines()
    assert len(lines) == 1 and "no movable joint" in lines[0] and "Traceback" not in lines[0]


def test_the_shipped_gain_file_records_its_plant():
    path = ROOT / "results" / "tuned_urdf_planar3.json"
    doc = json.loads(path.read_text())
    assert doc["plant"] == {"urdf": "robots/planar3.urdf"} == doc["config"]["plant"]
    cwd = os.getcwd()
    try:
        os.chdir(ROOT)  # the recorded path is relative to the current folder
        controller, _, gains, _ = gainset.read(path, expect_plant=doc["plant"])
        assert controller == "dob" and np.asarray(gains.k).shape == (6,)
        with pytest.raises(gainset.GainSetError, match=r"robots/planar3\.urdf, not 'two_link'"):
            gainset.read(path, expect_plant="two_link")
    finally:
        os.chdir(cwd)
