"""The rigid-body dynamics of a URDF against MuJoCo (an optional test dependency, installed by
the test extra): the mass matrix (``mj_fullM``), the bias ``C q' + G`` (``qfrc_bias``), the
joint damping (``qfrc_passive``) and the forward dynamics (``qacc`` of ``mj_forward`` under
``qfrc_applied``), to 1e-10, on the shipped planar3 arm and the spatial chain of
tests/test_urdf.py (skewed axes, rotated frames, a prismatic joint and a fixed joint). MuJoCo
reads the URDF itself (its own parser, fixed joints fused by its compiler), so nothing of
tuning.urdf is shared."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dobjax.plants import rigid_body
from tests.test_urdf import PLANAR3, SPATIAL
from tuning.urdf import read_chain

mujoco = pytest.importorskip("mujoco")

TOL = 1e-10


def _states(chain, rng, count=5):
    """Positions inside the joints' limits (MuJoCo adds no limit force there), any speeds."""
    lower = np.where(np.isfinite(chain.lower), chain.lower, -np.pi)
    upper = np.where(np.isfinite(chain.upper), chain.upper, np.pi)
    for _ in range(count):
        q = lower + (upper - lower) * rng.uniform(0.1, 0.9, chain.dof)
        yield q, rng.uniform(-2, 2, chain.dof), rng.uniform(-10, 10, chain.dof)


@pytest.mark.parametrize("source", ["planar3", "spatial"])
def test_mass_matrix_bias_and_forward_dynamics_agree_with_mujoco(source, tmp_path):
    path = PLANAR3
    if source == "spatial":
        path = tmp_path / "spatial.urdf"
        path.write_text(SPATIAL)
    chain, _ = read_chain(path)
    model = mujoco.MjModel.from_xml_path(str(path))
    assert model.nv == chain.dof  # the fixed joints fused, one dof per movable joint
    data = mujoco.MjData(model)
    np.testing.assert_allclose(model.dof_damping, chain.params.damping, rtol=0, atol=0)
    # mass_and_bias is what forward and the plant use; tests/test_urdf_config.py checks that
    # it is mass_matrix and bias
    mass_and_bias, forward = jax.jit(rigid_body.mass_and_bias), jax.jit(rigid_body.forward)
    for q, qd, u in _states(chain, np.random.default_rng(7)):
        data.qpos[:], data.qvel[:], data.qfrc_applied[:] = q, qd, u
        mujoco.mj_forward(model, data)
        assert not np.any(data.qfrc_constraint)  # inside the limits: no constraint force
        m_ref = np.zeros((chain.dof, chain.dof))
        mujoco.mj_fullM(model, data, m_ref)
        args = (jnp.asarray(q), jnp.asarray(qd))
        m, h = mass_and_bias(chain, chain.params, *args)
        np.testing.assert_allclose(m, m_ref, rtol=0, atol=TOL)
        # MuJoCo's bias is C q' + G; the damping is its passive force -D q'
        np.testing.assert_allclose(h, data.qfrc_bias - data.qfrc_passive, rtol=0, atol=TOL)
        acc = forward(chain, chain.params, *args, jnp.asarray(u), jnp.zeros(chain.dof))
        np.testing.assert_allclose(acc, data.qacc, rtol=TOL, atol=TOL)


# Files shaped like published ones (tests/data/gripper_arm.urdf, robots/arm7.urdf): MuJoCo reads
# the whole tree, every movable joint a degree of freedom, the fingers among them. With the
# fingers held at their locked positions and at rest, the kept joints' rows and columns of
# MuJoCo's mass matrix and bias are the locked robot's M and h, and its accelerations solve the
# kept block (a locked joint's acceleration is zero).
PUBLISHED = {
    "gripper_arm": ("tests/data/gripper_arm.urdf", ["j1", "j2", "j3"], 0.02),
    "arm7": ("robots/arm7.urdf", [f"joint_a{i}" for i in range(1, 8)], 0.03),
}


@pytest.mark.expensive  # 3 to 5 s each: builds the plants and compiles their dynamics
@pytest.mark.parametrize("source", sorted(PUBLISHED))
def test_published_shapes_agree_with_mujoco_with_the_gripper_locked(source):
    from pathlib import Path

    from tuning import urdf

    rel, kept, opening = PUBLISHED[source]
    path = Path(__file__).resolve().parents[1] / rel
    ref = {"urdf": str(path), "joints": kept, "lock": {"finger_joint1": opening}}
    chain = urdf.reduce(urdf.read_model(path), urdf.options(ref)).chain
    model = mujoco.MjModel.from_xml_path(str(path))
    data = mujoco.MjData(model)
    dof = [model.joint(name).dofadr[0] for name in kept]
    fingers = [model.joint(f"finger_joint{k}").qposadr[0] for k in (1, 2)]
    assert model.nv == len(kept) + 2 and chain.dof == len(kept)
    mass_and_bias = jax.jit(rigid_body.mass_and_bias)
    worst = 0.0
    for q, qd, u in _states(chain, np.random.default_rng(11)):
        data.qpos[:] = 0.0
        data.qvel[:] = 0.0
        data.qpos[dof], data.qvel[dof] = q, qd
        data.qpos[fingers] = opening  # the second finger mimics the first
        mujoco.mj_forward(model, data)
        m_full = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, data, m_full)
        m_ref = m_full[np.ix_(dof, dof)]
        h_ref = (data.qfrc_bias - data.qfrc_passive)[dof]
        m, h = mass_and_bias(chain, chain.params, jnp.asarray(q), jnp.asarray(qd))
        np.testing.assert_allclose(m, m_ref, rtol=0, atol=TOL)
        np.testing.assert_allclose(h, h_ref, rtol=0, atol=TOL)
        acc_ref = np.linalg.solve(m_ref, u - h_ref)
        acc = rigid_body.forward(chain, chain.params, jnp.asarray(q), jnp.asarray(qd),
                                 jnp.asarray(u), jnp.zeros(chain.dof))  # fmt: skip
        np.testing.assert_allclose(acc, acc_ref, rtol=TOL, atol=TOL)
        worst = max(worst, float(np.max(np.abs(m - m_ref))), float(np.max(np.abs(h - h_ref))))
    assert worst < TOL
