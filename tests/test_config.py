"""Tests of tuning.config: defaults, merging, and one-line errors that name the offending key."""

import copy
import dataclasses
import json
import math
from pathlib import Path

import pytest

from dobjax import simulation
from dobjax.sampling import Range
from tuning import config
from tuning.config import ConfigError
from tuning.schema import Config


def error_of(overrides=None, path=None) -> str:
    with pytest.raises(ConfigError) as e:
        config.load(path, overrides)
    msg = str(e.value)
    assert "\n" not in msg and msg.strip() == msg and msg, repr(msg)
    return msg


def write(tmp_path, text, name="cfg.json"):
    p = tmp_path / name
    p.write_text(text)
    return p


# ----------------------------------------------------------------------------- valid configs


def _without_dt(cfg):
    """The config less ``simulation.dt`` (which the defaults may leave to the controller)."""
    cfg = copy.deepcopy(cfg)
    del cfg["simulation"]["dt"]
    return cfg


def test_defaults_validate():
    cfg = config.load()
    assert isinstance(cfg, Config)
    assert _without_dt(cfg.to_dict()) == _without_dt(config.DEFAULTS)
    assert cfg.simulation.dt == 1e-3  # the DOB's step
    assert config.validate(copy.deepcopy(config.DEFAULTS)) == cfg
    d = config.distribution(cfg)
    assert Range(1.3, 1.7, False) == d.params.M
    assert d.params.alpha_m == Range(0.25, 0.5, True)
    assert d.params.g == Range(9.81, 9.81, False)
    assert d.phase == Range(0.0, 2.0 * math.pi, False)
    assert d.initial_offset == (Range(0.0, 0.0, False),) * 4


def test_load_does_not_modify_the_defaults(tmp_path):
    before = copy.deepcopy(config.DEFAULTS)
    config.load(overrides={"simulation": {"horizon": 0.3}, "distribution": {"params": {"M": 2.0}}})
    config.load(write(tmp_path, json.dumps({"optimizer": {"steps": 3}})))
    assert before == config.DEFAULTS


def test_file_then_overrides_are_merged(tmp_path):
    p = write(tmp_path, json.dumps({"simulation": {"horizon": 0.5}, "training": {"batch": 3}}))
    cfg = config.load(p, {"training": {"batch": 2}, "seed": 4})
    assert cfg.simulation.to_dict() == {
        "horizon": 0.5, "dt": 1e-3, "checkpoint": "auto", "control_period": None,
        "control_delay": 0,
    }  # fmt: skip
    assert config.load(overrides={"simulation": {"dt": 5e-4}}).simulation.dt == 5e-4
    zeros = dict.fromkeys(("phi", "dphi", "l", "dl"), 0.0)
    assert cfg.training.to_dict() == {
        "batch": 2, "heldout_batch": 64, "measurement_noise": zeros, "continuation": False,
    }  # fmt: skip
    assert cfg.seed == 4


def test_range_forms():
    cfg = config.load(
        overrides={
            "distribution": {
                "params": {"M": 1.4, "alpha_m": [0.3, 0.4], "k_m": {"low": 0.2, "high": 0.6}},
                "bias": {"low": 0.5, "high": 2.0, "log": True},
                "initial_offset": {"phi": [-0.1, 0.1]},
            }
        }
    )
    d = config.distribution(cfg)
    assert Range(1.4, 1.4, False) == d.params.M
    assert d.params.alpha_m == Range(0.3, 0.4, False)
    assert d.params.k_m == Range(0.2, 0.6, False)
    assert d.bias == Range(0.5, 2.0, True)
    assert d.initial_offset[0] == Range(-0.1, 0.1, False)
    assert d.initial_offset[1] == Range(0.0, 0.0, False)


def test_horizon_that_is_a_whole_number_of_steps_in_floating_point_is_accepted():
    coarse = {"constraints": {"max_pole": 2.0}}  # dt = 0.1 resolves no pole beyond 2 1/s
    for dt, steps in ((0.1, 3), (1e-3, 300)):  # 0.3 / 0.1 is 2.9999999999999996
        cfg = config.load(overrides={"simulation": {"horizon": 0.3, "dt": dt}, **coarse})
        assert cfg.simulation.horizon == 0.3 and cfg.simulation.dt == dt
        assert simulation.num_steps(0.3, dt) == steps


def test_the_step_must_resolve_the_pole_bound():
    """max_pole dt <= 0.2, whatever the controller: the bound is in 1/s, apart from the step."""
    assert config.load().constraints.max_pole == 200.0
    config.load(overrides={"simulation": {"dt": 1e-3}})  # 200 x 1e-3 = 0.2: resolved
    config.load(overrides={"simulation": {"dt": 5e-4}})
    with pytest.raises(config.ConfigError, match=r"simulation.dt.*constraints.max_pole.*0.4"):
        config.load(overrides={"simulation": {"dt": 2e-3, "horizon": 1.0}})
    config.load(overrides={"simulation": {"dt": 2e-3, "horizon": 1.0},
                           "constraints": {"max_pole": 100.0}})  # fmt: skip


# ----------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        ({"foo": 1}, "'foo'"),
        ({"optimizer": {"lr": 0.1}}, "'optimizer.lr'"),
        ({"distribution": {"params": {"mass": [1, 2]}}}, "'distribution.params.mass'"),
        ({"distribution": {"initial_offset": {"x": 0.0}}}, "'distribution.initial_offset.x'"),
        (
            {"distribution": {"params": {"M": {"low": 1, "high": 2, "lgo": True}}}},
            "'distribution.params.M.lgo'",
        ),
    ],
)
def test_unknown_key_is_named(overrides, key):
    msg = error_of(overrides)
    assert "unknown" in msg and key in msg, msg


def test_unknown_key_in_a_file_is_named(tmp_path):
    msg = error_of(path=write(tmp_path, '{"optimizer": {"lr": 0.1}}'))
    assert "unknown" in msg and "'optimizer.lr'" in msg, msg


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        ({"simulation": {"horizon": "0.3"}}, "simulation.horizon"),
        ({"training": {"batch": True}}, "training.batch"),
        ({"optimizer": {"learning_rate": False}}, "optimizer.learning_rate"),
        ({"objective": {"control_weight": None}}, "objective.control_weight"),
        ({"objective": {"error_weights": [1.0, "a"]}}, "objective.error_weights[1]"),
        ({"distribution": {"params": {"M": True}}}, "distribution.params.M"),
        ({"distribution": {"params": {"M": ["1.3", 1.7]}}}, "distribution.params.M"),
        ({"distribution": {"phase": {"low": 0, "high": 1, "log": "yes"}}}, "distribution.phase"),
        ({"simulation": 5}, "simulation"),
        ({"simulation": {"checkpoint": 1}}, "simulation.checkpoint"),
        ({"simulation": {"checkpoint": "always"}}, "simulation.checkpoint"),
        ({"training": {"batch": 2.5}}, "training.batch"),
        ({"optimizer": {"method": "sgd"}}, "optimizer.method"),
    ],
)
def test_wrong_type_is_named(overrides, key):
    msg = error_of(overrides)
    assert f"'{key}" in msg, msg  # the key, or a key below it ('distribution.phase.log')


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('{"objective": {"divergence_penalty": NaN}}', "objective.divergence_penalty"),
        ('{"simulation": {"horizon": Infinity}}', "simulation.horizon"),
        ('{"distribution": {"params": {"M": [NaN, 1.7]}}}', "distribution.params.M"),
        ('{"distribution": {"bias": {"low": -Infinity, "high": 0}}}', "distribution.bias"),
        ('{"objective": {"error_weights": [NaN, 1.0]}}', "objective.error_weights[0]"),
        ('{"optimizer": {"learning_rate": 1e400}}', "optimizer.learning_rate"),
    ],
)
def test_nan_and_infinity_are_rejected(tmp_path, text, key):
    assert not math.isfinite(sum(_numbers(json.loads(text))))  # json.loads accepts them
    msg = error_of(path=write(tmp_path, text))
    assert f"'{key}'" in msg and "finite" in msg, msg


def _numbers(tree):
    if isinstance(tree, dict):
        return [x for v in tree.values() for x in _numbers(v)]
    if isinstance(tree, list):
        return [x for v in tree for x in _numbers(v)]
    return [tree]


@pytest.mark.parametrize(
    ("overrides", "key", "words"),
    [
        ({"distribution": {"params": {"M": [-1.0, 2.0]}}}, "distribution.params.M", "positive"),
        ({"distribution": {"params": {"M": 0.0}}}, "distribution.params.M", "positive"),
        ({"distribution": {"params": {"k_m": [-0.5, 0.5]}}}, "distribution.params.k_m", "positive"),
        (
            {"distribution": {"params": {"alpha_s": -0.1}}},
            "distribution.params.alpha_s",
            "negative",
        ),
        (
            {"distribution": {"amplitude_scale": [-1, 1]}},
            "distribution.amplitude_scale",
            "negative",
        ),
        ({"distribution": {"frequency_scale": 0}}, "distribution.frequency_scale", "positive"),
        ({"simulation": {"dt": -1e-3}}, "simulation.dt", "positive"),
        ({"seed": -1}, "seed", "negative"),
        ({"objective": {"cvar_alpha": 1.0}}, "objective.cvar_alpha", "[0, 1)"),
        ({"cmaes": {"popsize": 1}}, "cmaes.popsize", "at least 2"),
        ({"optimizer": {"checkpoint_every": 0}}, "optimizer.checkpoint_every", "positive"),
    ],
)
def test_out_of_range_values_are_named(overrides, key, words):
    msg = error_of(overrides)
    assert f"'{key}'" in msg and words in msg, msg


@pytest.mark.parametrize(
    "value",
    [[2.0, 1.0], {"low": 1.7, "high": 1.3}, {"low": 1.7, "high": 1.3, "log": True}],
)
def test_empty_range(value):
    msg = error_of({"distribution": {"params": {"M": value}}})
    assert "'distribution.params.M'" in msg and "empty range" in msg, msg


@pytest.mark.parametrize(
    ("where", "value"),
    [
        (("params", "alpha_s"), {"low": 0.0, "high": 1.0, "log": True}),
        (("bias",), {"low": -1.0, "high": 1.0, "log": True}),
        (("amplitude_scale",), {"low": 0.0, "high": 0.0, "log": True}),
    ],
)
def test_log_range_needs_positive_low(where, value):
    over = {"distribution": {}}
    node = over["distribution"]
    for k in where[:-1]:
        node = node.setdefault(k, {})
    node[where[-1]] = value
    msg = error_of(over)
    key = "distribution." + ".".join(where)
    assert f"'{key}'" in msg and "log" in msg and "low > 0" in msg, msg


@pytest.mark.parametrize("value", [[1.0], [1.0, 2.0, 3.0], {"high": 2.0}])
def test_malformed_range(value):
    msg = error_of({"distribution": {"params": {"M": value}}})
    assert "'distribution.params.M'" in msg, msg


@pytest.mark.parametrize(("horizon", "dt"), [(0.3, 0.07), (1.0, 0.3), (1e-4, 1e-3), (0.3005, 1e-3)])
def test_horizon_not_a_multiple_of_dt(horizon, dt):
    msg = error_of({"simulation": {"horizon": horizon, "dt": dt}})
    assert "'simulation.horizon'" in msg and "whole number" in msg, msg


def test_missing_file(tmp_path):
    p = tmp_path / "nope.json"
    msg = error_of(path=p)
    assert str(p) in msg and "does not exist" in msg, msg


@pytest.mark.parametrize("text", ["{", '{"seed": 1,}', "", "seed = 1"])
def test_invalid_json(tmp_path, text):
    p = write(tmp_path, text)
    msg = error_of(path=p)
    assert str(p) in msg and "not valid JSON" in msg and "line" in msg, msg


@pytest.mark.parametrize("text", ["[1, 2]", "3", '"dob"', "null", "NaN"])
def test_non_object_json(tmp_path, text):
    p = write(tmp_path, text)
    msg = error_of(path=p)
    assert str(p) in msg and "JSON object" in msg, msg


def test_a_folder_instead_of_a_file(tmp_path):
    msg = error_of(path=tmp_path)
    assert str(tmp_path) in msg, msg


def test_file_that_is_not_utf8(tmp_path):
    """A binary or Latin-1 file is a ConfigError naming the file, like every other bad file
    (a UnicodeDecodeError would be a plain ValueError without the file's name)."""
    p = tmp_path / "latin1.json"
    p.write_bytes('{"controller": "döb"}'.encode("latin-1"))
    msg = error_of(path=p)
    assert str(p) in msg, msg


# ----------------------------------------------------------------------------- evaluation


def test_evaluation_defaults_and_noise():
    cfg = config.load()
    assert cfg.evaluation.scenarios == 1024 and cfg.evaluation.include_paper is True
    assert config.noise_distribution(cfg) is None  # all zero: the noise-free loop
    cfg = config.load(
        overrides={
            "evaluation": {
                "measurement_noise": {
                    "phi": [0.0, 0.01],
                    "dl": {"low": 1e-3, "high": 1e-2, "log": True},
                }
            }
        }
    )
    n = config.noise_distribution(cfg)
    assert n.std == (Range(0.0, 0.01), Range(0.0, 0.0), Range(0.0, 0.0), Range(1e-3, 1e-2, True))


@pytest.mark.parametrize(
    ("overrides", "key", "words"),
    [
        ({"evaluation": {"scenarios": 0}}, "evaluation.scenarios", "positive"),
        ({"evaluation": {"scenarios": 2.5}}, "evaluation.scenarios", "whole number"),
        ({"evaluation": {"chunk": 0}}, "evaluation.chunk", "positive"),
        ({"evaluation": {"chunk": True}}, "evaluation.chunk", "number"),
        ({"evaluation": {"memory_budget_mib": -1}}, "evaluation.memory_budget_mib", "positive"),
        ({"evaluation": {"include_paper": 1}}, "evaluation.include_paper", "true or false"),
        ({"evaluation": {"seed": -1}}, "evaluation.seed", "negative"),
        (
            {"evaluation": {"measurement_noise": {"l": -0.1}}},
            "evaluation.measurement_noise.l",
            "negative",
        ),
        (
            {"evaluation": {"measurement_noise": {"phi": [0.2, 0.1]}}},
            "evaluation.measurement_noise.phi",
            "empty range",
        ),
        (
            {"evaluation": {"measurement_noise": {"x": 0.1}}},
            "evaluation.measurement_noise.x",
            "unknown",
        ),
        ({"evaluation": {"n": 10}}, "evaluation.n", "unknown"),
    ],
)
def test_evaluation_errors(overrides, key, words):
    msg = error_of(overrides)
    assert f"'{key}'" in msg and words in msg, msg


# ----------------------------------------------------------------------------- the typed config


def test_the_config_is_typed_and_frozen():
    cfg = config.load(overrides={"distribution": {"params": {"M": [1.3, 1.5]}}})
    assert cfg.simulation.horizon == 5.0 and cfg.optimizer.method == "lbfgs"
    assert cfg.objective.error_weights == (1.0, 1.0)
    assert cfg.distribution.params["M"] == (1.3, 1.5)
    assert cfg.distribution.params["alpha_m"] == {"low": 0.25, "high": 0.5, "log": True}
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 1  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.simulation.dt = 1e-4  # type: ignore[misc]
    with pytest.raises(TypeError):
        cfg.distribution.params["M"] = 1.0  # type: ignore[index]
    assert hash(cfg) == hash(config.load(overrides={"distribution": {"params": {"M": [1.3, 1.5]}}}))


def test_to_dict_is_the_validated_json_form(tmp_path):
    """What files record: the values as written (ints stay ints, a range keeps its form), the
    keys in the defaults' order, the dt of the controller and whole numbers as ints filled in."""
    text = json.dumps({
        "simulation": {"horizon": 1},
        "training": {"batch": 4.0},
        "actuator": {"limit": [1500, 1200.5]},
        "distribution": {"params": {"M": [1, 2], "k_m": {"low": 0.25, "high": 0.5}}, "bias": 0},
        "evaluation": {"measurement_noise": {"phi": [0, 0.01]}},
    })  # fmt: skip
    p = write(tmp_path, text)
    merged = config._merge(config.defaults(), json.loads(text), "")
    merged["simulation"]["dt"] = 1e-3
    merged["training"]["batch"] = 4
    cfg = config.load(p)
    d = cfg.to_dict()
    assert d == merged
    assert json.dumps(d) == json.dumps(merged)  # types and key order too
    assert isinstance(d["simulation"]["horizon"], int) and isinstance(d["training"]["batch"], int)
    assert "log" not in d["distribution"]["params"]["k_m"]
    assert Config.from_dict(d) == cfg
    assert config.validate(copy.deepcopy(d)) == cfg
    d["seed"] = 99  # a fresh dict: the config does not change with it
    assert cfg.seed == 0 and cfg.to_dict()["seed"] == 0


def _within_config(recorded: dict, full: dict) -> bool:
    """Every key of ``recorded`` in ``full``, with the same value."""
    return all(
        k in full and (_within_config(v, full[k]) if isinstance(v, dict) and not
                       config._is_range_dict(v) else v == full[k])
        for k, v in recorded.items()
    )  # fmt: skip


def test_a_recorded_config_loads_back():
    """The config of every file of results/ (those of older versions lack the keys added since)
    loads back, its values kept and the rest at the defaults; the loaded config's JSON form
    loads back as the same config."""
    files = sorted((Path(__file__).parents[1] / "results").glob("*.json"))
    recorded = [d["config"] for d in (json.loads(p.read_text()) for p in files) if "config" in d]
    assert len(recorded) >= 10
    for r in recorded:
        cfg = config.load(None, r)
        assert _within_config(r, cfg.to_dict())
        assert config.load(None, cfg.to_dict()) == cfg


def test_from_dict_wants_every_key():
    d = config.load().to_dict()
    del d["evaluation"]["seed"]
    with pytest.raises(ValueError, match=r"EvaluationConfig.*missing keys \['seed'\]"):
        Config.from_dict(d)


def test_anti_windup():
    assert config.load().actuator.anti_windup is True
    assert config.load(overrides={"actuator": {"anti_windup": False}}).actuator.anti_windup is False
    for value in (1, 0, "true", None, [True]):
        msg = error_of({"actuator": {"anti_windup": value}})
        assert "'actuator.anti_windup'" in msg and "true or false" in msg, msg
