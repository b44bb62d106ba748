"""Plants from URDF files: tuning.urdf (the parser) and dobjax.plants.rigid_body (the dynamics).

The references are independent of the spatial-vector code: the two-link arm's textbook model
(dobjax.plants.two_link), and a Lagrangian model written here in numpy from the links'
Jacobians (``M = sum m J_v^T J_v + J_w^T R I R^T J_w``, ``G`` from the potential, ``C`` from the
Christoffel symbols of ``M`` by central differences), which reads the URDF with its own few
lines of ElementTree and keeps the links behind fixed joints as bodies of their own.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dobjax.plants import rigid_body, two_link
from tuning.urdf import UrdfError, from_urdf, read_chain

ROBOTS = Path(__file__).resolve().parents[1] / "robots"
TWO_LINK = ROBOTS / "two_link.urdf"
PLANAR3 = ROBOTS / "planar3.urdf"

# A spatial chain: skewed axes, rotated joint and inertial frames, off-diagonal inertias, a
# prismatic joint and a fixed joint carrying a link with its own mass.
SPATIAL = """<?xml version="1.0"?>
<robot name="spatial">
  <link name="base"/>
  <link name="a"><inertial><origin xyz="0.05 0.02 0.2" rpy="0.1 0.2 0.3"/><mass value="2.0"/>
    <inertia ixx="0.03" ixy="0.002" ixz="-0.001" iyy="0.025" iyz="0.003" izz="0.01"/>
  </inertial></link>
  <link name="b"><inertial><origin xyz="0.2 -0.03 0.01" rpy="-0.4 0.1 0.7"/><mass value="1.5"/>
    <inertia ixx="0.004" ixy="0.0005" ixz="0.0002" iyy="0.02" iyz="-0.0004" izz="0.018"/>
  </inertial></link>
  <link name="b_extra"><inertial><origin xyz="0.01 0.02 -0.03" rpy="0.5 0 0.2"/>
    <mass value="0.4"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.002" iyz="0" izz="0.0015"/>
  </inertial></link>
  <link name="c"><inertial><origin xyz="0 0.01 0.1"/><mass value="1.0"/>
    <inertia ixx="0.005" ixy="0" ixz="0.0003" iyy="0.005" iyz="0" izz="0.001"/>
  </inertial></link>
  <link name="d"><inertial><origin xyz="0.03 0 0.05" rpy="0 0.3 0"/><mass value="0.7"/>
    <inertia ixx="0.0012" ixy="0.0001" ixz="0" iyy="0.0009" iyz="0" izz="0.0007"/>
  </inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/><dynamics damping="0.4"/></joint>
  <joint name="j2" type="continuous"><parent link="a"/><child link="b"/>
    <origin xyz="0.1 0.05 0.3" rpy="0.3 -0.2 0.5"/><axis xyz="1 1 0"/>
    <dynamics damping="0.2"/></joint>
  <joint name="fix" type="fixed"><parent link="b"/><child link="b_extra"/>
    <origin xyz="0.25 0.0 0.05" rpy="0.2 0.1 -0.3"/></joint>
  <joint name="j3" type="prismatic"><parent link="b_extra"/><child link="c"/>
    <origin xyz="0.05 0.02 0" rpy="0 0.4 0.1"/><axis xyz="0 0.6 0.8"/>
    <limit lower="-0.2" upper="0.3" effort="1" velocity="1"/><dynamics damping="3.0"/></joint>
  <joint name="j4" type="revolute"><parent link="c"/><child link="d"/>
    <origin xyz="0 0 0.2" rpy="0.2 0 0"/><axis xyz="0.3 -0.2 0.9"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/><dynamics damping="0.1"/></joint>
</robot>
"""


# ---------------------------------------------------------------------------------------------
# The numpy reference


def _vec(text, default="0 0 0"):
    return np.array([float(v) for v in (text or default).split()])


def _rpy(r, p, y):
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _about(axis, angle):
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def _origin(el):
    o = el.find("origin")
    if o is None:
        return np.eye(3), np.zeros(3)
    return _rpy(*_vec(o.get("rpy"))), _vec(o.get("xyz"))


def reference_spec(text):
    """The joints in file order (the test files list them root to tip), each with its child."""
    root = ET.fromstring(text)
    links = {link.get("name"): link for link in root.findall("link")}
    spec = []
    for joint in root.findall("joint"):
        rot, pos = _origin(joint)
        axis_el = joint.find("axis")
        axis = _vec(None if axis_el is None else axis_el.get("xyz"), "1 0 0")
        dyn = joint.find("dynamics")
        inertial = links[joint.find("child").get("link")].find("inertial")
        r_in, com = _origin(inertial)
        ie = inertial.find("inertia")
        ixx, ixy, ixz, iyy, iyz, izz = (
            float(ie.get(k)) for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
        )
        inertia = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
        spec.append(
            dict(
                kind={"continuous": "revolute"}.get(joint.get("type"), joint.get("type")),
                rot=rot,
                pos=pos,
                axis=axis / np.linalg.norm(axis),
                damping=0.0 if dyn is None else float(dyn.get("damping")),
                mass=float(inertial.find("mass").get("value")),
                com=com,
                inertia=r_in @ inertia @ r_in.T,
            )
        )
    return spec


def reference_mass_and_gravity(spec, q, g):
    n = len(q)
    rot, pos, k = np.eye(3), np.zeros(3), 0
    joints = []  # (kind, world axis, world point)
    mass_matrix, gravity = np.zeros((n, n)), np.zeros(n)
    for j in spec:
        r_j, p_j = rot @ j["rot"], pos + rot @ j["pos"]
        z = r_j @ j["axis"]
        if j["kind"] == "revolute":
            rot, pos = r_j @ _about(j["axis"], q[k]), p_j
            joints.append(("r", z, p_j))
            k += 1
        elif j["kind"] == "prismatic":
            rot, pos = r_j, p_j + z * q[k]
            joints.append(("p", z, pos))
            k += 1
        else:
            rot, pos = r_j, p_j
        c = pos + rot @ j["com"]
        jv, jw = np.zeros((3, n)), np.zeros((3, n))
        for i, (kind, axis, point) in enumerate(joints):
            if kind == "r":
                jv[:, i], jw[:, i] = np.cross(axis, c - point), axis
            else:
                jv[:, i] = axis
        inertia = rot @ j["inertia"] @ rot.T
        mass_matrix += j["mass"] * jv.T @ jv + jw.T @ inertia @ jw
        gravity -= j["mass"] * jv.T @ g
    return mass_matrix, gravity


def reference_bias(spec, q, qd, g, h=1e-3):
    n = len(q)
    dm = []
    for k in range(n):
        e = np.zeros(n)
        e[k] = h

        def m(shift, e=e):
            return reference_mass_and_gravity(spec, q + shift * e, g)[0]

        # dM/dq_k by Richardson-extrapolated central differences (error ~ h^4)
        dm.append((8 * (m(1) - m(-1)) - (m(2) - m(-2))) / (12 * h))
    coriolis = np.array(
        [
            sum(
                (dm[k][i, j] - 0.5 * dm[i][j, k]) * qd[j] * qd[k]
                for j in range(n)
                for k in range(n)
            )
            for i in range(n)
        ]
    )
    _, gravity = reference_mass_and_gravity(spec, q, g)
    damping = np.array([j["damping"] for j in spec if j["kind"] != "fixed"])
    return coriolis + gravity + damping * qd


def _state(q, qd):
    return jnp.stack([jnp.asarray(q), jnp.asarray(qd)], axis=1).reshape(-1)


# ---------------------------------------------------------------------------------------------
# (1) the two-link arm


@pytest.mark.expensive  # compiles the URDF plant's programs (2 s)
def test_two_link_urdf_is_the_textbook_model():
    plant, params = from_urdf(TWO_LINK)
    assert plant.dof == 2 and plant.axes == ("q1", "q2")
    nominal = two_link.NOMINAL_PARAMS
    dyn = jax.jit(plant.dynamics)
    inv = jax.jit(plant.inverse)
    rng = np.random.default_rng(27)
    worst = worst_d = worst_inv = worst_ref_inv = 0.0
    for _ in range(50):
        x = jnp.asarray(rng.uniform(-3, 3, 4))
        u = jnp.asarray(rng.uniform(-20, 20, 2))
        d = jnp.asarray(rng.uniform(-5, 5, 2))
        zero = jnp.zeros(2)
        got = dyn(params, x, u, zero)
        worst = max(worst, float(jnp.max(jnp.abs(got - two_link.dynamics(nominal, x, u, zero)))))
        got_d = dyn(params, x, u, d)
        expect_d = two_link.dynamics(nominal, x, u, d)
        worst_d = max(worst_d, float(jnp.max(jnp.abs(got_d - expect_d))))
        # inverse inverts dynamics: the input giving the accelerations of (u, d) is u - d
        back = inv(params, x, got_d[1::2])
        worst_inv = max(worst_inv, float(jnp.max(jnp.abs(back - (u - d)))))
        v = jnp.asarray(rng.uniform(-30, 30, 2))
        ref = two_link.inverse(nominal, x, v)
        worst_ref_inv = max(worst_ref_inv, float(jnp.max(jnp.abs(inv(params, x, v) - ref))))
    assert worst < 1e-10 and worst_d < 1e-10
    assert worst_inv < 1e-10 and worst_ref_inv < 1e-10


# ---------------------------------------------------------------------------------------------
# (2) against the Lagrangian reference


@pytest.mark.expensive  # compiles RNEA for two chains (3.3 s)
@pytest.mark.parametrize("source", ["planar3", "spatial"])
def test_rnea_against_the_lagrangian(source, tmp_path):
    if source == "planar3":
        path, text = PLANAR3, PLANAR3.read_text()
    else:
        path = tmp_path / "spatial.urdf"
        path.write_text(SPATIAL)
        text = SPATIAL
    chain, _ = read_chain(path)
    plant, params = from_urdf(path)
    chain = jax.tree_util.tree_map(jnp.asarray, chain)
    spec = reference_spec(text)
    g = np.array([0.0, 0.0, -9.81])
    n = chain.dof
    mass = jax.jit(lambda p, q: rigid_body.mass_matrix(chain, p, q))
    bias = jax.jit(lambda p, q, qd: rigid_body.bias(chain, p, q, qd))
    dyn = jax.jit(plant.dynamics)
    rng = np.random.default_rng(3)
    worst_m = worst_h = worst_f = 0.0
    for _ in range(10):
        q = rng.uniform(-1.5, 1.5, n)
        qd = rng.uniform(-2, 2, n)
        m_ref, _ = reference_mass_and_gravity(spec, q, g)
        h_ref = reference_bias(spec, q, qd, g)
        m = np.asarray(mass(params, jnp.asarray(q)))
        h = np.asarray(bias(params, jnp.asarray(q), jnp.asarray(qd)))
        worst_m = max(worst_m, np.max(np.abs(m - m_ref)))
        worst_h = max(worst_h, np.max(np.abs(h - h_ref)))
        assert np.allclose(m, m.T, rtol=0, atol=1e-14)
        assert np.min(np.linalg.eigvalsh(m)) > 0
        u, d = rng.uniform(-10, 10, n), rng.uniform(-2, 2, n)
        acc_ref = np.linalg.solve(m_ref, u - d - h_ref)
        acc = np.asarray(dyn(params, _state(q, qd), jnp.asarray(u), jnp.asarray(d)))[1::2]
        worst_f = max(worst_f, np.max(np.abs(acc - acc_ref)))
    assert worst_m < 1e-12, worst_m
    assert worst_h < 1e-10, worst_h
    assert worst_f < 1e-9, worst_f  # M^-1 amplifies the reference bias error


def test_fixed_joints_merge_and_locked_joints(tmp_path):
    chain, name = read_chain(PLANAR3)
    assert name == "planar3" and chain.names == ("shoulder", "elbow", "wrist")
    # the 0.5 kg flange 0.32 m out on the 1 kg wrist link (centre 0.14 m)
    assert chain.params.mass[2] == pytest.approx(1.5)
    assert chain.params.com[2][0] == pytest.approx((0.14 + 0.5 * 0.32) / 1.5)
    iyy = 0.0076 + 0.0003 + 1.0 * (0.14 - 0.2) ** 2 + 0.5 * (0.32 - 0.2) ** 2
    assert chain.params.inertia[2][1, 1] == pytest.approx(iyy)
    # locking the wrist is the file with a fixed wrist joint
    locked, lp = from_urdf(PLANAR3, joints=["shoulder", "elbow"])
    text = PLANAR3.read_text().replace('name="wrist" type="revolute"', 'name="wrist" type="fixed"')
    (tmp_path / "fixed.urdf").write_text(text)
    fixed, fp = from_urdf(tmp_path / "fixed.urdf")
    assert locked.dof == fixed.dof == 2
    x, u = jnp.array([0.3, -0.2, 0.5, 1.0]), jnp.array([10.0, 3.0])
    a = jax.jit(locked.dynamics)(lp, x, u, jnp.zeros(2))
    b = jax.jit(fixed.dynamics)(fp, x, u, jnp.zeros(2))
    assert float(jnp.max(jnp.abs(a - b))) < 1e-12
    # the revolute limits are the valid region
    plant, _ = from_urdf(PLANAR3)
    inside = jnp.array([2.9, 0.0, -2.5, 0.0, 2.5, 0.0])
    assert not bool(plant.out_of_range(inside))
    assert bool(plant.out_of_range(inside.at[2].set(-2.7)))
    assert not bool(plant.out_of_range(tuple(inside)))
    two, _ = from_urdf(TWO_LINK)  # continuous: no limits, only the runaway check
    assert not bool(two.out_of_range(jnp.array([50.0, 0.0, -50.0, 0.0])))


# ---------------------------------------------------------------------------------------------
# (3) gradients and (4) jit and vmap


def _rollout_cost(plant, nominal, steps=100, dt=2e-3):
    """Computed torque on the nominal model tracking a sine, the true arm ``params``: explicit
    Euler (the gradient of a rollout of RK4 steps compiles several times slower)."""
    n = plant.dof
    t = jnp.arange(steps) * dt

    def cost(params):
        def f(x, u):
            return plant.dynamics(params, x, u, jnp.full(n, 0.5))

        def step(x, tk):
            ref = 0.3 * jnp.sin(2.0 * tk + jnp.arange(n))
            dref = 0.6 * jnp.cos(2.0 * tk + jnp.arange(n))
            q, qd = x[0::2], x[1::2]
            v = -400.0 * (q - ref) - 40.0 * (qd - dref)
            x = x + dt * f(x, plant.inverse(nominal, x, v))
            return x, jnp.sum((x[0::2] - ref) ** 2)

        _, errors = jax.lax.scan(step, jnp.zeros(2 * n), t)
        return jnp.sum(errors) * dt

    return cost


@pytest.mark.expensive  # compiles the spatial chain's three plant functions (3 s)
def test_input_response_is_the_mass_matrix_solve(tmp_path):
    """``Plant.input_response`` (the DOB's anti-windup drive, ``M^-1 w``) equals numpy's solve
    with the mass matrix that RNEA gives column by column (``M e_j = RNEA(q, 0, e_j) - G``) and
    the difference of two forward-dynamics calls, on the spatial chain;
    ``acceleration_change`` is exactly zero for equal inputs."""
    path = tmp_path / "spatial.urdf"
    path.write_text(SPATIAL)
    plant, nominal = from_urdf(path)
    n = plant.dof
    rng = np.random.default_rng(3)
    for _ in range(3):
        x = jnp.asarray(rng.uniform(-0.15, 0.15, 2 * n))
        u, w = jnp.asarray(rng.normal(size=n)), jnp.asarray(rng.normal(size=n))
        rest = x.at[1::2].set(0.0)
        g = plant.inverse(nominal, rest, jnp.zeros(n))
        m = np.stack([np.asarray(plant.inverse(nominal, rest, e) - g) for e in jnp.eye(n)], 1)
        got = np.asarray(plant.input_response(nominal, x, w))
        np.testing.assert_allclose(got, np.linalg.solve(m, np.asarray(w)), rtol=1e-11, atol=1e-12)
        zero = jnp.zeros(n)
        acc = plant.accelerations
        diff = acc(nominal, x, u + w, zero) - acc(nominal, x, u, zero)
        np.testing.assert_allclose(plant.acceleration_change(nominal, x, u, u + w), diff,
                                   rtol=1e-10, atol=1e-12)  # fmt: skip
        assert np.all(np.asarray(plant.acceleration_change(nominal, x, u, u)) == 0.0)


@pytest.mark.slow  # 16 s compiling the gradients: in .ci/run's -m slow step
def test_gradient_of_a_rollout_wrt_a_link_mass():
    plant, nominal = from_urdf(PLANAR3)
    cost = _rollout_cost(plant, nominal)

    def of_mass(m):
        return cost(nominal._replace(mass=nominal.mass.at[1].set(m)))

    m0 = 3.6  # the true elbow link 20% heavier than modelled
    grad = float(jax.jit(jax.grad(of_mass))(m0))
    h = 1e-4
    f = jax.jit(of_mass)
    fd = (float(f(m0 + h)) - float(f(m0 - h))) / (2 * h)
    assert grad != 0.0
    assert abs(grad - fd) <= 1e-6 * abs(fd), (grad, fd)
    # and the gradients of a batch of plants, by vmap
    batch = jax.tree_util.tree_map(lambda leaf: jnp.stack([leaf, 1.1 * leaf]), nominal)
    x, v = jnp.array([0.4, 0.5, -0.6, -0.2, 0.9, 1.1]), jnp.array([1.0, -2.0, 3.0])
    grads = jax.jit(jax.vmap(jax.grad(lambda p: jnp.sum(plant.inverse(p, x, v) ** 2))))(batch)
    assert grads.mass.shape == (2, 3) and bool(jnp.all(jnp.isfinite(grads.inertia)))


@pytest.mark.expensive  # compiles the batched URDF dynamics and their gradient (4 s)
def test_jit_and_vmap_over_a_batch_of_params():
    plant, nominal = from_urdf(PLANAR3)
    scales = jnp.array([0.8, 1.0, 1.3, 1.7])
    batch = nominal._replace(
        mass=nominal.mass[None, :] * scales[:, None],
        com=jnp.broadcast_to(nominal.com, (4, 3, 3)),
        inertia=nominal.inertia[None] * scales[:, None, None, None],
        damping=nominal.damping[None, :] * scales[::-1, None],
    )
    x = jnp.array([0.4, 0.5, -0.6, -0.2, 0.9, 1.1])
    u, d = jnp.array([30.0, 10.0, 2.0]), jnp.array([1.0, -0.5, 0.2])
    batched = jax.jit(jax.vmap(plant.dynamics, in_axes=(0, None, None, None)))(batch, x, u, d)
    v = jnp.array([1.0, -2.0, 3.0])
    inv = jax.jit(jax.vmap(plant.inverse, in_axes=(0, None, None)))(batch, x, v)
    dyn, inverse = jax.jit(plant.dynamics), jax.jit(plant.inverse)
    for k in range(len(scales)):
        one = jax.tree_util.tree_map(lambda leaf, k=k: leaf[k], batch)
        assert jnp.allclose(batched[k], dyn(one, x, u, d), rtol=1e-13, atol=1e-12)
        assert jnp.allclose(inv[k], inverse(one, x, v), rtol=1e-13, atol=1e-12)
    # vmap over states too, and gradients of a batch
    xs = jnp.stack([x, 0.5 * x, -x])
    states = jax.vmap(dyn, in_axes=(None, 0, None, None))(nominal, xs, u, d)
    assert states.shape == (3, 6)
    for k in range(3):
        assert jnp.allclose(states[k], dyn(nominal, xs[k], u, d), rtol=1e-13, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# (5) what is refused

_LINK = (
    '<link name="{0}"><inertial><mass value="1"/>'
    '<inertia ixx="1" iyy="1" izz="1"/></inertial></link>'
)


def _joint(name, parent, child, kind="revolute"):
    return (
        f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
        '<axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>'
    )


def _robot(*parts):
    return '<?xml version="1.0"?><robot name="bad">' + "".join(parts) + "</robot>"


BAD = {
    "malformed": ('<robot name="x"><link name="a"></robot>', "malformed"),
    "not a robot": ("<model/>", "not <robot>"),
    "floating": (
        _robot('<link name="w"/>', _LINK.format("a"), _joint("j", "w", "a", "floating")),
        "floating",
    ),
    "planar": (
        _robot('<link name="w"/>', _LINK.format("a"), _joint("j", "w", "a", "planar")),
        "planar",
    ),
    "closed chain": (
        _robot(
            '<link name="w"/>',
            _LINK.format("a"),
            _LINK.format("b"),
            _joint("j1", "w", "a"),
            _joint("j2", "a", "b"),
            _joint("j3", "w", "b"),
        ),
        "closed chain",
    ),
    "branches": (
        _robot(
            '<link name="w"/>',
            _LINK.format("a"),
            _LINK.format("b"),
            _joint("j1", "w", "a"),
            _joint("j2", "w", "b"),
        ),
        "branches",
    ),
    "no movable joint": (
        _robot('<link name="w"/>', _LINK.format("a"), _joint("j", "w", "a", "fixed")),
        "no movable joint",
    ),
    "no inertial": (
        _robot('<link name="w"/>', '<link name="a"/>', _joint("j", "w", "a")),
        "no <inertial>",
    ),
    "unknown link": (_robot('<link name="w"/>', _joint("j", "w", "a")), "unknown child link"),
    "bad number": (
        _robot(
            '<link name="w"/>',
            '<link name="a"><inertial><mass value="heavy"/><inertia ixx="1"/></inertial></link>',
            _joint("j", "w", "a"),
        ),
        "heavy",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_refused_in_one_line(case, tmp_path):
    text, words = BAD[case]
    path = tmp_path / "bad.urdf"
    path.write_text(text)
    with pytest.raises(UrdfError) as info:
        from_urdf(path)
    message = str(info.value)
    assert isinstance(info.value, ValueError)
    assert "\n" not in message and words in message, message


def test_missing_file_and_bad_joint_selection(tmp_path):
    with pytest.raises(UrdfError, match="no URDF file"):
        from_urdf(tmp_path / "absent.urdf")
    with pytest.raises(UrdfError, match="names the fixed joint 'flange'"):
        from_urdf(PLANAR3, joints=["shoulder", "flange"])
    with pytest.raises(UrdfError, match="not in order on one path from the root"):
        from_urdf(PLANAR3, joints=["elbow", "shoulder"])
