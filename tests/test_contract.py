"""One contract for every registered controller, tuning method and plant kind.

The parameters come from the registries themselves (:data:`tuning.registry.NAMES`,
:data:`tuning.methods.NAMES`, :func:`tuning.plants.names` and a URDF robot), in the manner of
diffrax's ``all_ode_solvers``: a new controller, method or plant gets every check here without a
test written for it, and :func:`test_the_contract_covers_every_registered_entry` fails if one is
left out.

- every controller on every plant it is available for: its :class:`~tuning.problem.Problem`
  jits and vmaps (a batch of two scenarios, finite), and the cost's reverse-mode gradient with
  respect to the free variables matches central finite differences (float64);
- every method: a two-step run under the driver, interrupted after one step and resumed from its
  checkpoint, ends bit for bit where the uninterrupted run ends; and a bad value of its budget
  or of its own section is a one-line config error naming the key.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from tuning import config, methods, plants, registry, stages
from tuning.config import ConfigError
from tuning.problem import Problem

#: A URDF robot stands for the plants read from a file.
URDF = {"urdf": "robots/two_link.urdf"}
#: Every plant kind: the registered plants and a URDF robot.
PLANTS = [*plants.names(), URDF]
#: A rollout of 20 steps, two scenarios.
SHORT = {"simulation": {"horizon": 0.02}, "training": {"batch": 2, "heldout_batch": 1}}


def _label(p) -> str:
    return p if isinstance(p, str) else "urdf"


def pairs() -> list[tuple[str, object]]:
    """Every (controller, plant) the registry has gains, and so a start, for."""
    return [(c, p) for p in PLANTS for c in registry.NAMES if registry.available(c, p)]


def marked_pairs() -> list:
    """:func:`pairs`, marked ``slow`` (CI runs them in its slow step) beyond the default run's:
    every controller on the arm and the DOB on every other plant. A URDF robot's gradient
    program compiles in 25 s or more (the default run checks the URDF dynamics and their
    gradients in tests/test_urdf.py and tests/test_urdf_config.py)."""
    return [(c, p) if _label(p) == "arm" or (c == "dob" and _label(p) != "urdf")
            else pytest.param(c, p, marks=pytest.mark.slow) for c, p in pairs()]  # fmt: skip


def test_the_contract_covers_every_registered_entry():
    covered = {(c, _label(p)) for c, p in pairs()}
    for c in registry.NAMES:  # every controller on the arm, the plant of the paper
        assert (c, "arm") in covered, c
    for p in plants.names():  # every registered plant with the paper's controller
        assert ("dob", p) in covered, p
    assert ("dob", "urdf") in covered
    assert set(METHODS) == set(methods.NAMES)


@pytest.mark.expensive
@pytest.mark.parametrize(("controller", "plant"), marked_pairs(), ids=lambda v: _label(v))
def test_every_controller_and_plant_jits_vmaps_and_differentiates(controller, plant):
    cfg = config.load(None, {**SHORT, "plant": plant, "controller": controller})
    problem = Problem.of(cfg)
    z0 = problem.start()
    batch = problem.training
    x0, unravel = ravel_pytree(z0)
    # one program: the cost, its information and the gradient (each scenario's own rollout)
    vg = jax.jit(jax.value_and_grad(lambda x: problem.batch_loss(unravel(x), batch), has_aux=True))
    (cost, info), g = vg(x0)
    assert np.isfinite(float(cost)) and int(info.diverged) == 0
    assert info.per_scenario.shape == (2,) and np.all(np.isfinite(info.per_scenario))
    g = np.asarray(g)
    assert np.all(np.isfinite(g)) and np.any(g != 0)
    v = np.random.default_rng(0).standard_normal(x0.size)
    v /= np.linalg.norm(v)
    h = 1e-5
    fd = (float(vg(x0 + h * v)[0][0]) - float(vg(x0 - h * v)[0][0])) / (2 * h)
    assert float(g @ v) == pytest.approx(fd, rel=1e-4, abs=1e-12 * max(1.0, abs(fd)))
    m = problem.metrics(problem.param.to_gains(z0), batch)  # the vmapped forward evaluation
    assert m["rms_error"].shape == (2, problem.spec.plant.dof)
    assert np.all(np.isfinite(m["rms_error"])) and not np.any(m["diverged"])


def _method_config(name: str) -> dict:
    """A two-step job of the method on the arm (the epigraph's aggregate is the worst case)."""
    spec = methods.get(name)
    section, key = spec.budget
    over = {**SHORT, "optimizer": {"method": name, "checkpoint_every": 1}, "cmaes": {"popsize": 2}}
    over.setdefault(section, {})
    over[section] = {**over.get(section, {}), key: 2 * (2 if spec.counts_rollouts else 1)}
    if name == "epigraph":
        over["objective"] = {"aggregate": "max"}
    if spec.check(config.load(None, over)) is not None:
        pytest.fail(
            f"the contract's config does not suit {name}: {spec.check(config.load(None, over))}"
        )
    return over


METHODS = methods.NAMES


@pytest.mark.expensive
@pytest.mark.parametrize("name", METHODS)
def test_every_method_resumes_bit_for_bit(name, tmp_path):
    cfg = config.load(None, _method_config(name))
    problem = Problem.of(cfg)
    z0 = problem.start()
    whole = stages.tune_once(problem, z0, tmp_path / "whole.ckpt.npz")
    path = tmp_path / "cut.ckpt.npz"
    assert stages.tune_once(problem, z0, path, stop_after=1) is None and path.exists()
    resumed = stages.tune_once(problem, z0, path, resume=True)
    for a, b in zip(jax.tree.leaves(whole.z), jax.tree.leaves(resumed.z), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert whole.reason == resumed.reason
    assert [r.get("cost") for r in whole.history] == [r.get("cost") for r in resumed.history]
    assert whole.summary["method"] == name


@pytest.mark.parametrize("name", METHODS)
def test_a_bad_section_of_every_method_is_one_line(name):
    spec = methods.get(name)
    section, key = spec.budget
    with pytest.raises(ConfigError, match=f"'{section}.{key}'") as e:
        config.load(None, {"optimizer": {"method": name}, section: {key: -1}})
    assert "\n" not in str(e.value)
    if spec.settings is not None:  # the method's own section refuses an unknown key
        with pytest.raises(ConfigError, match=f"unknown config key '{spec.section}.nonsense'"):
            config.load(None, {spec.section: {"nonsense": 1}})


def test_every_method_is_a_choice_of_the_config_and_the_command_line():
    from tuning import cli, schema

    assert schema.METHODS == methods.NAMES
    for spec in methods.SPECS.values():
        if spec.settings is not None:  # the schema collected its section
            assert spec.section in config.load().to_dict()
    text = json.dumps(cli.build_parser().parse_args(["tune", "--method", METHODS[-1]]).method)
    assert METHODS[-1] in text
    with pytest.raises(ValueError, match="unknown tuning method"):
        methods.get("newton")


@pytest.mark.expensive  # draws and compares three batches (3 s)
def test_problem_batches_are_the_seeds_and_extra_scenarios_join_the_training_batch():
    cfg = config.load(None, SHORT)
    p = Problem.of(cfg)
    again = Problem.of(cfg)
    for a, b in zip(jax.tree.leaves(p.training), jax.tree.leaves(again.training), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    grown = p.with_extra(p.heldout)
    assert jax.tree.leaves(grown.training)[0].shape[0] == 3
    first = jax.tree.leaves(grown.training)[0]
    np.testing.assert_array_equal(np.asarray(first[:2]), np.asarray(jax.tree.leaves(p.training)[0]))
    assert not np.array_equal(
        np.asarray(jax.tree.leaves(p.training)[0]), np.asarray(jnp.stack([first[2]] * 2))
    )
