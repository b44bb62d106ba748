"""Tests of tuning.config and tuning.schema: defaults, merging, one-line errors that name the
offending key, the declarations and their walker, the controller and plant specs, and
``dobjax config`` / ``dobjax --version``."""

import copy
import dataclasses
import json
import math
import pickle
import re
from importlib import metadata
from pathlib import Path

import pytest

from dobjax import simulation
from dobjax.sampling import Range
from tuning import cli, config, plants, registry, schema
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
    """The config less the keys a ``null`` default leaves to another: ``simulation.dt`` (to
    the controller) and ``certificate.seed`` (to the seed)."""
    cfg = copy.deepcopy(cfg)
    del cfg["simulation"]["dt"]
    del cfg["certificate"]["seed"]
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
        "control_delay": 0, "discretisation": "euler",
    }  # fmt: skip
    assert config.load(overrides={"simulation": {"dt": 5e-4}}).simulation.dt == 5e-4
    zeros = dict.fromkeys(("phi", "dphi", "l", "dl"), 0.0)
    assert cfg.training.to_dict() == {
        "batch": 2, "heldout_batch": 64, "measurement_noise": zeros, "continuation": False,
        "worst_case_rounds": 0, "worst_cases": 4, "starts": 1, "start_spread": 1.4,
        "goal_continuation": True, "goal_rounds": 3, "goal_scenarios": 1024,
        "goal_iterations": 30,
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
    merged["certificate"]["seed"] = merged["seed"] + 2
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


def _restrict(d: dict, like: dict) -> dict:
    """``d`` with only the keys of ``like`` (section by section), in ``d``'s order."""
    return {
        k: _restrict(v, like[k]) if isinstance(v, dict) and isinstance(like[k], dict)
        and not config._is_range_dict(v) and k not in _MAPPINGS else v
        for k, v in d.items() if k in like
    }  # fmt: skip


def test_a_complete_recorded_config_loads_back_byte_for_byte():
    """Gain files record ``to_dict()`` and a checkpoint's fingerprint hashes it: every recorded
    config loads back to the same JSON on the keys it records, types and key order included
    (the keys declared after it was written take their defaults)."""
    files = sorted((Path(__file__).parents[1] / "results").glob("*.json"))
    recorded = [d["config"] for d in (json.loads(p.read_text()) for p in files) if "config" in d]
    assert len(recorded) >= 14
    for r in recorded:
        assert json.dumps(_restrict(config.load(None, r).to_dict(), r)) == json.dumps(r)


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


# ----------------------------------------------------------------------------- the declarations


def _leaf_paths(d: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in d.items():
        if isinstance(v, dict) and not config._is_range_dict(v) and k not in _MAPPINGS:
            out += _leaf_paths(v, f"{prefix}{k}.")
        else:
            out.append(prefix + k)
    return out


#: The keys whose value is an object of the plant's names, not a section (or, the task's, an
#: object with a kind).
_MAPPINGS = {"params", "measurement_noise", "initial_offset", "reference", "disturbance"}


def test_every_key_is_declared_once_with_a_description():
    decl = dict(schema.declarations())
    for plant in plants.names():
        assert _leaf_paths(config.defaults(plant)) == list(decl)  # the same keys, in order
    for path, k in decl.items():
        assert k.doc and "\n" not in k.doc and k.doc == k.doc.strip(), path
        assert k.check.describe(), path


@pytest.mark.parametrize("plant", plants.names())
def test_the_defaults_of_every_plant_validate(plant):
    d = schema.defaults(plant)
    cfg = config.validate(copy.deepcopy(d))
    assert cfg == config.load(None, {"plant": plant})
    assert cfg.plant == plant and cfg.simulation.dt == registry.get("dob").dt
    assert _without_dt(cfg.to_dict()) == _without_dt(d)
    assert cfg.parsed["plant"] is plants.get(plant)  # the domain value of each key
    assert cfg.parsed["controller"] is registry.get("dob")


def test_the_docs_table_of_keys_is_current():
    """docs/config.md is what ``python -m tuning.schema --markdown`` writes; regenerate it with
    that command after changing a declaration."""
    committed = (Path(__file__).parents[1] / "docs" / "config.md").read_text()
    table = schema.markdown()
    assert committed == table
    for path, _ in schema.declarations():
        assert f"| `{path}` |" in table, path


@dataclasses.dataclass(frozen=True)
class _Toy(schema.Section):
    n: int = schema.key(3, schema.Number(positive=True, whole=True), "a count")
    mode: str = schema.key("a", schema.Choice(("a", "b")), "a mode")
    alpha: float = schema.key(0.5, schema.Number(nonneg=True, below=0.75), "a level")


def test_the_walker_reads_nothing_but_the_declarations():
    """The walker checks any section by its declarations: whole numbers written back as ints,
    the domain values by key, and the one-line errors worded as the config's."""
    d = {"n": 4.0, "mode": "b", "alpha": 0}
    values = schema.walk(d, _Toy)
    assert d == {"n": 4, "mode": "b", "alpha": 0} and isinstance(d["n"], int)
    assert dict(values) == {"n": 4, "mode": "b", "alpha": 0.0}
    for bad, msg in (
        ({"n": 0, "mode": "a", "alpha": 0}, "config key 'n' must be positive, got 0"),
        (
            {"n": 1, "mode": "c", "alpha": 0},
            "config key 'mode' must be one of ['a', 'b'], got " + json.dumps("c"),
        ),
        ({"n": 1, "mode": "a", "alpha": 0.8}, "config key 'alpha' must be in [0, 0.75), got 0.8"),
        ({"n": 1, "mode": "a", "alpha": 0, "x": 1}, "unknown config key 'x'"),
        ({"n": 1, "mode": "a"}, "config key 'alpha' is missing"),
    ):
        with pytest.raises(ConfigError) as e:
            schema.walk(bad, _Toy)
        assert str(e.value) == msg
    assert [p for p, _ in schema.declarations(_Toy)] == ["n", "mode", "alpha"]


def test_leaves_are_parsed_once_into_domain_types():
    cfg = config.load(overrides={
        "actuator": {"limit": [1500, 1200.5]},
        "training": {"measurement_noise": {"phi": [0, 1e-3]}},
        "evaluation": {"measurement_noise": {"l": 1e-3}},
    })  # fmt: skip
    assert "parsed" in vars(cfg)  # set by the walk of load, not parsed again on use
    p = cfg.parsed
    assert p["actuator.limit"] == (1500.0, 1200.5) == config.observer_limit(cfg)
    assert config.rollout_options(cfg)["input_limit"] == (1500.0, 1200.5)
    assert p["distribution.params"].M.low == 1.3 and p["distribution.params"].M.high == 1.7
    assert config.training_noise_distribution(cfg).std[0] == Range(0.0, 1e-3, False)
    assert config.noise_distribution(cfg).std[2] == Range(1e-3, 1e-3, False)
    assert p["distribution"].centre is None  # the centre is the plant's, built at each call
    d = config.distribution(cfg)
    assert d.centre is not None and d._replace(centre=None) == p["distribution"]
    # a config built otherwise parses on first use, to the same values
    again = Config.from_dict(cfg.to_dict())
    assert "parsed" not in vars(again) and again.parsed == p
    ideal = config.ideal_loop(cfg)
    assert config.observer_limit(ideal) is None
    assert config.training_noise_distribution(ideal) is None
    # pickled without them (they hold functions); parsed again after
    back = pickle.loads(pickle.dumps(cfg))
    assert back == cfg and config.observer_limit(back) == (1500.0, 1200.5)


def test_the_checks_between_keys_run_after_every_key():
    """A bad key is named before a combination of good ones is refused."""
    msg = error_of({"simulation": {"control_delay": 1}, "evaluation": {"scenarios": 0}})
    assert "'evaluation.scenarios'" in msg, msg
    msg = error_of({"simulation": {"control_delay": 1}})
    assert "needs 'simulation.control_period'" in msg, msg


# ----------------------------------------------------------------------------- the specs


def test_no_branch_on_a_controller_or_plant_name_outside_the_specs():
    """Controllers and plants differ by their specs (tuning/registry.py, tuning/plants.py),
    not by comparisons of their names elsewhere in tuning/."""
    names = "|".join((*registry.NAMES, *plants.names()))
    branch = re.compile(rf"""(==|!=) ?["']({names})["']|["']({names})["'] ?(==|!=)""")
    root = Path(__file__).parents[1] / "tuning"
    found = [
        f"{p.relative_to(root)}:{i}: {line.strip()}"
        for p in sorted(root.rglob("*.py"))
        if p.name not in ("registry.py", "plants.py") or p.parent != root
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if branch.search(line)
    ]
    assert not found, found
    assert branch.search('if controller == "dob":') and branch.search("'arm' != plant")


def test_the_plant_spec_gives_the_axis_labels():
    assert plants.get("arm").axis_labels == ["phi [rad]", "l [m]"]
    assert plants.get("two_link").axis_labels == ["q1 [rad]", "q2 [rad]"]
    assert plants.get("arm")._replace(units=None).axis_labels == ["phi", "l"]


def test_the_controller_spec_gives_parameterisation_gains_and_step():
    from tuning import gainset
    from tuning import parameterisation as pz

    for name, entry in registry.CONTROLLERS.items():
        assert entry.name == name and entry.display
        assert entry.parameterisation in pz.PARAMETERISATIONS
        assert pz.for_controller(name).name == name
        assert config.load(None, {"controller": name}).simulation.dt == entry.dt
        gains = registry.paper_gains(name)
        described = gainset.describe_gains(name, gains)
        assert ("derived" in described) == (pz.for_controller(name).derived is not None)
    assert registry.get("adaptive").dt == 2.5e-4
    assert set(gainset.describe_gains("dob", registry.paper_gains("dob"))["derived"]) == {
        "P", "K_o",
    }  # fmt: skip
    with pytest.raises(ValueError, match="unknown controller 'nope'"):
        pz.for_controller("nope")
    with pytest.raises(ValueError, match="no gains for plant 'two_link'"):
        registry.paper_gains("adaptive", "two_link")
    msg = error_of({"plant": "two_link", "controller": "adaptive"})
    assert "'controller'" in msg and "not available for plant 'two_link'" in msg, msg


def test_the_arm_length_check_is_the_arm_spec_s():
    assert plants.get("two_link").checks == ()
    (check,) = plants.get("arm").checks
    assert check(config.distribution(config.load())) is None
    msg = error_of({"distribution": {"initial_offset": {"l": -2.0}}})
    assert msg.startswith("config key 'distribution.initial_offset.l' = -2 starts the arm at")


# ----------------------------------------------------------------------------- dobjax config


def _cli(capsys, argv):
    capsys.readouterr()
    try:
        code = cli.main(argv)
    except SystemExit as e:  # argparse: --version, bad flags
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


def _strict(text: str):
    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


CONFIG_FILES = sorted((Path(__file__).parents[1] / "configs").glob("*.json"))


@pytest.mark.parametrize("plant", ["arm", "two_link"])
def test_dobjax_config_prints_the_effective_config(capsys, plant):
    code, out, err = _cli(capsys, ["config", "--plant", plant])
    assert code == 0 and err == "", err
    printed = _strict(out)
    assert out == json.dumps(printed, indent=2) + "\n"  # indent 2
    assert config.load(None, printed) == config.load(None, {"plant": plant})
    assert printed == config.load(None, {"plant": plant}).to_dict()


@pytest.mark.parametrize("path", CONFIG_FILES, ids=[p.name for p in CONFIG_FILES])
def test_dobjax_config_round_trips_every_shipped_config(capsys, path):
    code, out, err = _cli(capsys, ["config", "--config", str(path)])
    # a published URDF's unused elements are one note on stderr (docs/urdf.md), nothing else
    assert code == 0 and all(line.startswith("note: ") for line in err.splitlines()), err
    printed = _strict(out)
    assert config.load(None, printed) == config.load(path)
    assert json.dumps(printed) == json.dumps(config.load(path).to_dict())  # types, key order


def test_dobjax_config_plant_flag_over_a_file(capsys, tmp_path):
    p = write(tmp_path, json.dumps({"training": {"batch": 4.0}, "seed": 3}))
    code, out, _ = _cli(capsys, ["config", "--config", str(p), "--plant", "two_link"])
    printed = _strict(out)
    assert code == 0 and printed["plant"] == "two_link" and printed["training"]["batch"] == 4
    assert config.load(None, printed) == config.load(p, {"plant": "two_link"})


@pytest.mark.parametrize(
    ("content", "words"),
    [
        ('{"seed": -1}', "'seed'"),
        ('{"optimizer": {"lr": 0.1}}', "'optimizer.lr'"),
        ("{", "not valid JSON"),
        ('{"simulation": {"horizon": NaN}}', "'simulation.horizon'"),
    ],
)
def test_dobjax_config_refuses_a_bad_config_in_one_line(capsys, tmp_path, content, words):
    p = write(tmp_path, content)
    code, out, err = _cli(capsys, ["config", "--config", str(p)])
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("dobjax config: error: ") and words in err, err
    assert "Traceback" not in err


def test_dobjax_config_refuses_a_missing_file_and_an_unknown_plant(capsys, tmp_path):
    code, out, err = _cli(capsys, ["config", "--config", str(tmp_path / "nope.json")])
    assert code == 2 and out == "" and "does not exist" in err and err.count("\n") == 1
    code, out, err = _cli(capsys, ["config", "--plant", "pendulum"])
    assert code == 2 and out == "" and "--plant" in err and err.count("\n") == 1


def test_dobjax_version(capsys):
    code, out, err = _cli(capsys, ["--version"])
    assert code == 0 and err == ""
    assert out == f"dobjax {metadata.version('dobjax')}\n"
