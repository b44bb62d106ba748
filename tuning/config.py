"""Job configuration: embedded defaults, a JSON file merged over them, and strict validation.

:func:`load` returns the typed, frozen :class:`~tuning.schema.Config`; the defaults and what
files record are its JSON form (:meth:`~tuning.schema.Config.to_dict`). Every problem is a
:class:`ConfigError` whose one-line message names the offending key. A range is written as a
number (fixed), ``[low, high]`` (uniform) or ``{"low": .., "high": .., "log": true}``
(log-uniform).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from dobjax import simulation
from dobjax.sampling import NoiseDistribution, Range, ScenarioDistribution
from tuning import io, limits, plants, registry
from tuning.errors import UserError
from tuning.parameterisation import MAX_POLE_PERIOD, MAX_POLE_STEP
from tuning.schema import Config, freeze, to_json

CONTROLLERS = registry.NAMES
AGGREGATES = ("mean", "cvar", "max")
METHODS = ("lbfgs", "adam", "cmaes")
SCHEDULES = ("constant", "cosine")
# reverse-mode policies besides true / false: those of dobjax.simulation.rollout_summary, and
# "auto", which lets tuning.objective pick by the memory of the batch
CHECKPOINTS = ("auto", *(c for c in simulation.CHECKPOINTS if isinstance(c, str)))


#: Default integration step per controller [s] (:data:`tuning.registry.CONTROLLERS` says why).
DEFAULT_DT = {name: entry.dt for name, entry in registry.CONTROLLERS.items()}


class ConfigError(UserError, ValueError):
    """An invalid configuration; the message names the key."""


#: The sections that depend on the plant ("distribution", "objective.error_weights",
#: "evaluation.measurement_noise") come from its spec (:mod:`tuning.plants`): :func:`defaults`.
_BASE: dict[str, Any] = {
    "plant": "arm",
    "controller": "dob",
    "seed": 0,
    # dt None: 1e-3, or 2.5e-4 for the stiff adaptive loop (see dobjax.paper.DT_ADAPTIVE).
    # control_period [s]: None, the continuous-time controller; else the sampled-data one (a whole
    # number of steps dt, zero-order hold), its command applied control_delay (0 or 1) periods
    # after its sample (dobjax.simulation, docs/deployment.md)
    "simulation": {
        "horizon": 5.0,
        "dt": None,
        "checkpoint": "auto",
        "control_period": None,
        "control_delay": 0,
    },
    # limit: None, or one positive bound per input (the plant gets clip(u, -limit, limit));
    # anti_windup: the DOB's observer is driven by the applied input (docs/deployment.md)
    "actuator": {"limit": None, "anti_windup": True},
    "objective": {
        "error_weights": None,  # per axis, from the plant
        "control_weight": 0.0,
        "smoothness_weight": 0.0,
        "aggregate": "mean",
        "cvar_alpha": 0.9,
        "divergence_penalty": 10.0,
    },
    # measurement_noise: as evaluation.measurement_noise, for the training and held-out batches
    # (drawn once from the seed: the same draws at every tuning step; held-out draws its own).
    # continuation: tune on the ideal loop first (no control period, delay, limit or noise),
    # then on this config from its result (tuning.tune, docs/deployment.md#continuation)
    "training": {
        "batch": 16,
        "heldout_batch": 64,
        "measurement_noise": None,
        "continuation": False,
    },
    "optimizer": {
        "method": "lbfgs",
        "steps": 150,
        "learning_rate": 0.3,
        "schedule": "cosine",
        "warmup_steps": 10,
        "clip_norm": 1.0,
        "checkpoint_every": 10,
    },
    # the default method (tuning.lbfgs): "iterations" is its budget, "starts" > 1 runs that many
    # starting points (the start and seeded perturbations of it) in one batch, keeping the best
    "lbfgs": {
        "iterations": 150,
        "memory": 10,
        "linesearch_steps": 20,
        "first_step": 0.1,
        "grad_tol": 1e-10,
        "stall_tol": 1e-4,
        "stall_iterations": 5,
        "starts": 1,
        "start_spread": 0.3,
    },
    "cmaes": {"popsize": 8, "sigma0": 0.3},
    # max_pole [1/s]: no design pole faster (simulation.dt must resolve it); min_margin: of the
    # correction gain's Eq. (5); barrier: the weight of Adam's log-barrier
    "constraints": {"max_pole": 200.0, "min_margin": 0.05, "barrier": 0.01},
    "distribution": None,  # the plant's: params, amplitude and frequency scales, phase, bias,
    # and initial_offset per state component (the arm's phi, dphi, l, dl)
    # dobjax evaluate: the scenarios are drawn from "distribution" above (per scenario index, so
    # every gain set sees the same draws); tune uses training.measurement_noise instead.
    "evaluation": {
        "scenarios": 1024,
        "seed": 0,
        "chunk": None,  # scenarios per compiled batch; None: derived from memory_budget_mib
        "memory_budget_mib": 1024,
        "include_paper": True,
        # standard deviation of the noise on each measured state component (the arm's phi
        # [rad], dphi [rad/s], l [m], dl [m/s]), from the plant
        "measurement_noise": None,
    },
}


def defaults(plant: str = "arm") -> dict[str, Any]:
    """The embedded defaults for the plant of that name (:mod:`tuning.plants`)."""
    spec = plants.get(plant)
    cfg = copy.deepcopy(_BASE)
    cfg["plant"] = plant
    cfg["objective"]["error_weights"] = list(spec.error_weights)
    zeros = {c: 0.0 for c in spec.components}
    cfg["distribution"] = {**copy.deepcopy(spec.distribution), "initial_offset": dict(zeros)}
    cfg["evaluation"]["measurement_noise"] = dict(zeros)
    cfg["training"]["measurement_noise"] = dict(zeros)
    return cfg


#: The defaults of the default plant, the telescopic arm.
DEFAULTS: dict[str, Any] = defaults("arm")

#: The arm's state components, as the config names them.
NOISE_COMPONENTS = plants.get("arm").components


def _merge(base: dict, over: dict, path: str) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        key = f"{path}{k}"
        if k not in base:
            raise ConfigError(f"unknown config key '{key}'")
        if isinstance(base[k], dict) and not _is_range_dict(base[k]):
            if not isinstance(v, dict):
                raise ConfigError(f"config key '{key}' must be an object")
            out[k] = _merge(base[k], v, key + ".")
        else:
            out[k] = v
    return out


def _is_range_dict(v) -> bool:
    return isinstance(v, dict) and set(v) <= {"low", "high", "log"} and "low" in v


def _number(v, key: str, *, positive=False, nonneg=False, integer=False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ConfigError(f"config key '{key}' must be a number, got {_show(v)}")
    if isinstance(v, int) and abs(v) > MAX_INT:
        raise ConfigError(f"config key '{key}' is too large, got {_show(v)}")
    if not math.isfinite(v):
        raise ConfigError(f"config key '{key}' must be finite, got {v}")
    if integer and int(v) != v:
        raise ConfigError(f"config key '{key}' must be a whole number, got {v}")
    if positive and not v > 0:
        raise ConfigError(f"config key '{key}' must be positive, got {v}")
    if nonneg and v < 0:
        raise ConfigError(f"config key '{key}' must not be negative, got {v}")
    return int(v) if integer else float(v)


#: The largest integer a config takes (a JSON integer beyond it does not fit a float64 exactly).
MAX_INT = 2**53


def _show(v, limit: int = 60) -> str:
    """A value in an error message: its JSON, cut to ``limit`` characters."""
    try:
        text = json.dumps(v)
    except (ValueError, TypeError, RecursionError):
        text = repr(v)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _whole(section: dict, name: str, key: str, **kw) -> int:
    """A whole number, written back as an int (JSON's ``16.0`` where an integer is meant)."""
    section[name] = _number(section[name], key, integer=True, **kw)
    return section[name]


def _choice(v, key: str, options) -> str:
    if not isinstance(v, str | bool | int | float | type(None)):
        raise ConfigError(f"config key '{key}' must be one of {list(options)}, got {_show(v)}")
    if v not in options:
        raise ConfigError(f"config key '{key}' must be one of {list(options)}, got {_show(v)}")
    return v


def parse_range(v, key: str, *, positive=False, nonneg=False) -> Range:
    """A range from its JSON form; errors name the key."""
    if isinstance(v, dict):
        unknown = set(v) - {"low", "high", "log"}
        if unknown:
            raise ConfigError(f"unknown config key '{key}.{sorted(unknown)[0]}'")
        if "low" not in v or "high" not in v:
            raise ConfigError(f"config key '{key}' needs both 'low' and 'high'")
        low, high, log = v["low"], v["high"], v.get("log", False)
        if not isinstance(log, bool):
            raise ConfigError(f"config key '{key}.log' must be true or false")
    elif isinstance(v, list):
        if len(v) != 2:
            raise ConfigError(f"config key '{key}' must be [low, high], got {len(v)} values")
        (low, high), log = v, False
    else:
        low = high = v
        log = False
    low = _number(low, key, positive=positive, nonneg=nonneg)
    high = _number(high, key, positive=positive, nonneg=nonneg)
    if low > high:
        raise ConfigError(f"config key '{key}' is an empty range: low {low} > high {high}")
    if log and not low > 0:
        raise ConfigError(f"config key '{key}' is log-uniform and needs low > 0, got {low}")
    return Range(low, high, log)


def validate(cfg: dict) -> Config:
    """Checks every value of a merged config (its JSON form, which it completes in place: the
    controller's dt, whole numbers as ints); returns it as a :class:`Config` or raises
    ConfigError."""
    _choice(cfg["plant"], "plant", plants.names())
    spec = plants.get(cfg["plant"])
    _choice(cfg["controller"], "controller", CONTROLLERS)
    try:
        registry.paper_gains(cfg["controller"], cfg["plant"])
    except ValueError:
        raise ConfigError(
            f"config key 'controller': {cfg['controller']!r} is not available for plant "
            f"{cfg['plant']!r} (the adaptive controller's regressor is the arm's, Eq. 7)"
        ) from None
    cfg["seed"] = _number(cfg["seed"], "seed", nonneg=True, integer=True)
    limits.check_seed(cfg["seed"], "config key 'seed'")
    s = cfg["simulation"]
    _number(s["horizon"], "simulation.horizon", positive=True)
    if s["dt"] is None:
        s["dt"] = DEFAULT_DT[cfg["controller"]]
    _number(s["dt"], "simulation.dt", positive=True)
    c = s["checkpoint"]
    if not (isinstance(c, bool) or (isinstance(c, str) and c in CHECKPOINTS)):
        raise ConfigError(
            "config key 'simulation.checkpoint' must be true, false, "
            + ", ".join(json.dumps(c) for c in CHECKPOINTS) + f", got {_show(c)}"
        )  # fmt: skip
    ratio = s["horizon"] / s["dt"]
    if not ratio <= limits.MAX_STEPS:  # before round(): inf has no whole number of steps
        raise ConfigError(
            f"config keys 'simulation.horizon' / 'simulation.dt' = {s['horizon']:g} / "
            f"{s['dt']:g} give {ratio:.3g} steps per rollout, beyond the limit of "
            f"{limits.MAX_STEPS:g}"
        )
    n = round(ratio)
    if abs(n * s["dt"] - s["horizon"]) > 1e-9 * s["horizon"]:
        raise ConfigError("config key 'simulation.horizon' is not a whole number of steps dt")
    o = cfg["objective"]
    w = o["error_weights"]
    if not isinstance(w, list) or len(w) != spec.plant.dof:
        raise ConfigError(
            "config key 'objective.error_weights' must be one weight per axis ["
            + ", ".join(f"w_{a}" for a in spec.axes) + "]"
        )  # fmt: skip
    for i, wi in enumerate(w):
        _number(wi, f"objective.error_weights[{i}]", nonneg=True)
    _number(o["control_weight"], "objective.control_weight", nonneg=True)
    _number(o["smoothness_weight"], "objective.smoothness_weight", nonneg=True)
    _choice(o["aggregate"], "objective.aggregate", AGGREGATES)
    _number(o["divergence_penalty"], "objective.divergence_penalty", nonneg=True)
    a = _number(o["cvar_alpha"], "objective.cvar_alpha", nonneg=True)
    if not a < 1:
        raise ConfigError(f"config key 'objective.cvar_alpha' must be in [0, 1), got {a}")
    t = cfg["training"]
    _whole(t, "batch", "training.batch", positive=True)
    _whole(t, "heldout_batch", "training.heldout_batch", positive=True)
    if not isinstance(t["continuation"], bool):
        raise ConfigError(
            "config key 'training.continuation' must be true or false, got "
            + _show(t["continuation"])
        )
    p = cfg["optimizer"]
    _choice(p["method"], "optimizer.method", METHODS)
    _whole(p, "steps", "optimizer.steps", nonneg=True)
    _number(p["learning_rate"], "optimizer.learning_rate", positive=True)
    _choice(p["schedule"], "optimizer.schedule", SCHEDULES)
    _whole(p, "warmup_steps", "optimizer.warmup_steps", nonneg=True)
    _number(p["clip_norm"], "optimizer.clip_norm", positive=True)
    _whole(p, "checkpoint_every", "optimizer.checkpoint_every", positive=True)
    c = cfg["cmaes"]
    pop = c["popsize"] = _number(c["popsize"], "cmaes.popsize", positive=True, integer=True)
    if pop < 2:
        raise ConfigError(f"config key 'cmaes.popsize' must be at least 2, got {pop}")
    _number(c["sigma0"], "cmaes.sigma0", positive=True)
    q = cfg["lbfgs"]
    _whole(q, "iterations", "lbfgs.iterations", nonneg=True)
    _whole(q, "memory", "lbfgs.memory", positive=True)
    _whole(q, "linesearch_steps", "lbfgs.linesearch_steps", positive=True)
    _number(q["first_step"], "lbfgs.first_step", positive=True)
    _number(q["grad_tol"], "lbfgs.grad_tol", nonneg=True)
    _number(q["stall_tol"], "lbfgs.stall_tol", nonneg=True)
    _whole(q, "stall_iterations", "lbfgs.stall_iterations", positive=True)
    _whole(q, "starts", "lbfgs.starts", positive=True)
    _number(q["start_spread"], "lbfgs.start_spread", nonneg=True)
    k = cfg["constraints"]
    max_pole = _number(k["max_pole"], "constraints.max_pole", positive=True)
    if max_pole * s["dt"] > MAX_POLE_STEP:
        raise ConfigError(
            f"config key 'simulation.dt' = {s['dt']:g} s does not resolve 'constraints.max_pole' "
            f"= {max_pole:g} 1/s (|pole| dt = {max_pole * s['dt']:.3g} > {MAX_POLE_STEP}): use "
            f"dt <= {MAX_POLE_STEP / max_pole:.3g} s or a smaller max_pole"
        )
    _number(k["min_margin"], "constraints.min_margin", nonneg=True)
    _number(k["barrier"], "constraints.barrier", nonneg=True)
    _validate_deployment(cfg, spec, max_pole)
    _scenario_distribution(cfg["plant"], cfg["distribution"])  # validates the ranges
    e = cfg["evaluation"]
    _whole(e, "scenarios", "evaluation.scenarios", positive=True)
    _whole(e, "seed", "evaluation.seed", nonneg=True)
    limits.check_seed(e["seed"], "config key 'evaluation.seed'")
    if e["chunk"] is not None:
        _whole(e, "chunk", "evaluation.chunk", positive=True)
    _number(e["memory_budget_mib"], "evaluation.memory_budget_mib", positive=True)
    if not isinstance(e["include_paper"], bool):
        raise ConfigError("config key 'evaluation.include_paper' must be true or false")
    _evaluation_noise(cfg["plant"], e["measurement_noise"])  # validates the noise ranges
    config = Config.from_dict(cfg)
    check_simulable(config)
    return config


def _validate_deployment(cfg: dict, spec, max_pole: float) -> None:
    """The sampled-data, actuator and training-noise keys (docs/deployment.md)."""
    s = cfg["simulation"]
    period = s["control_period"]
    if period is not None:
        period = _number(period, "simulation.control_period", positive=True)
        m = round(period / s["dt"])
        if m < 1 or abs(m * s["dt"] - period) > 1e-9 * period:
            raise ConfigError(
                f"config key 'simulation.control_period' = {period:g} s is not a whole number "
                f"of steps simulation.dt = {s['dt']:g} s"
            )
        if max_pole * period > MAX_POLE_PERIOD + 1e-12:
            raise ConfigError(
                f"config key 'simulation.control_period' = {period:g} s is too slow for "
                f"'constraints.max_pole' = {max_pole:g} 1/s (|pole| T = {max_pole * period:.3g}"
                f" > {MAX_POLE_PERIOD}): use constraints.max_pole <= "
                f"{MAX_POLE_PERIOD / period:.4g} 1/s or a shorter period"
            )
    delay = s["control_delay"]
    if isinstance(delay, bool) or delay not in (0, 1):
        raise ConfigError(
            f"config key 'simulation.control_delay' must be 0 or 1 (periods), got "
            f"{json.dumps(delay)}"
        )
    if delay and period is None:
        raise ConfigError(
            "config key 'simulation.control_delay' needs 'simulation.control_period' (a delay "
            "of the sampled-data controller)"
        )
    lim = cfg["actuator"]["limit"]
    if lim is not None:
        if not isinstance(lim, list) or len(lim) != spec.plant.dof:
            raise ConfigError(
                "config key 'actuator.limit' must be null or one positive bound per input ["
                + ", ".join(f"u{i + 1}" for i in range(spec.plant.dof)) + "]"
            )  # fmt: skip
        for i, v in enumerate(lim):
            _number(v, f"actuator.limit[{i}]", positive=True)
    if not isinstance(cfg["actuator"]["anti_windup"], bool):
        raise ConfigError(
            "config key 'actuator.anti_windup' must be true or false, got "
            + _show(cfg["actuator"]["anti_windup"])
        )
    _training_noise(cfg["plant"], cfg["training"]["measurement_noise"])  # validates the ranges


def rollout_options(cfg: Config) -> dict[str, Any]:
    """The rollout keywords of the sampled-data controller and the actuator of a config
    (:func:`dobjax.simulation.rollout_summary`)."""
    s, lim = cfg.simulation, cfg.actuator.limit
    return {
        "control_period": None if s.control_period is None else float(s.control_period),
        "control_delay": int(s.control_delay),
        "input_limit": None if lim is None else tuple(float(v) for v in lim),
    }


def ideal_loop(cfg: Config) -> Config:
    """The config without its deployment: the continuous-time controller, no actuator limit,
    no training noise, no continuation (the first stage of ``training.continuation``).
    Everything else, the constraints included, is kept."""
    noise = freeze({k: 0.0 for k in plants.get(cfg.plant).components})
    return dataclasses.replace(
        cfg,
        simulation=dataclasses.replace(cfg.simulation, control_period=None, control_delay=0),
        actuator=dataclasses.replace(cfg.actuator, limit=None),
        training=dataclasses.replace(cfg.training, measurement_noise=noise, continuation=False),
    )


def observer_limit(cfg: Config) -> tuple[float, ...] | None:
    """The input limit the controller's anti-windup reads: the actuator's, unless
    ``actuator.anti_windup`` is false (then None, as without a limit)."""
    lim = cfg.actuator.limit
    if lim is None or not cfg.actuator.anti_windup:
        return None
    return tuple(float(v) for v in lim)


def training_noise_distribution(cfg: Config) -> NoiseDistribution | None:
    """The training (and held-out) measurement-noise distribution; None when every deviation
    is fixed at 0 (then the rollouts run without noise, exactly as before)."""
    return _training_noise(cfg.plant, to_json(cfg.training.measurement_noise))


def _training_noise(plant: str, n) -> NoiseDistribution | None:
    if not isinstance(n, dict):
        raise ConfigError("config key 'training.measurement_noise' must be an object")
    components = plants.get(plant).components
    std = tuple(
        parse_range(n.get(k, 0.0), f"training.measurement_noise.{k}", nonneg=True)
        for k in components
    )
    unknown = set(n) - set(components)
    if unknown:
        raise ConfigError(f"unknown config key 'training.measurement_noise.{sorted(unknown)[0]}'")
    return _noise_or_none(std)


def _noise_or_none(std: tuple[Range, ...]) -> NoiseDistribution | None:
    if all(r.low == 0.0 and r.high == 0.0 for r in std):
        return None
    return NoiseDistribution(std)


def budget_key(method: str) -> tuple[str, str]:
    """Where a method's budget lives in the config (what ``--steps`` sets)."""
    return ("lbfgs", "iterations") if method == "lbfgs" else ("optimizer", "steps")


def budget(cfg: Config) -> int:
    """The budget of the config's method (:func:`budget_key`)."""
    section, key = budget_key(cfg.optimizer.method)
    return getattr(getattr(cfg, section), key)


def noise_distribution(cfg: Config) -> NoiseDistribution | None:
    """The evaluation's measurement-noise distribution; None when every deviation is fixed at 0
    (then the rollout runs without noise, exactly as before)."""
    return _evaluation_noise(cfg.plant, to_json(cfg.evaluation.measurement_noise))


def _evaluation_noise(plant: str, n: dict) -> NoiseDistribution | None:
    return _noise_or_none(tuple(
        parse_range(n[k], f"evaluation.measurement_noise.{k}", nonneg=True)
        for k in plants.get(plant).components
    ))  # fmt: skip


def distribution(cfg: Config) -> ScenarioDistribution:
    """The scenario distribution of a config, centred on the plant's default scenario (the
    paper's, for the arm)."""
    return _scenario_distribution(cfg.plant, cfg.distribution.to_dict())


def _scenario_distribution(plant: str, d: dict) -> ScenarioDistribution:
    spec = plants.get(plant)
    fields = type(spec.nominal)._fields
    params = type(spec.nominal)(
        *(
            parse_range(
                d["params"][f],
                f"distribution.params.{f}",
                positive=f in spec.positive,
                nonneg=f not in spec.positive,
            )
            for f in fields
        )
    )
    offsets = tuple(
        parse_range(d["initial_offset"][k], f"distribution.initial_offset.{k}")
        for k in spec.components
    )
    return ScenarioDistribution(
        centre=spec.scenario(),
        params=params,
        amplitude_scale=parse_range(
            d["amplitude_scale"], "distribution.amplitude_scale", nonneg=True
        ),
        frequency_scale=parse_range(
            d["frequency_scale"], "distribution.frequency_scale", positive=True
        ),
        phase=parse_range(d["phase"], "distribution.phase"),
        bias=parse_range(d["bias"], "distribution.bias"),
        initial_offset=offsets,
    )


def load(path: str | Path | None = None, overrides: Mapping | None = None) -> Config:
    """Defaults, merged with the JSON file at ``path`` and then ``overrides`` (JSON forms, as a
    file or the command line writes them); validated.

    The defaults are those of the plant the file or the overrides name (``"plant"``; the arm
    if neither does), so that ``{"plant": "two_link"}`` alone is a complete config. A config a
    file recorded (``Config.to_dict()``, or one from before a key was added) loads back as
    ``load(None, recorded)``.
    """
    user = None
    if path is not None:
        user = io.read_json(path, "config file", ConfigError)
    plant = (overrides or {}).get("plant", (user or {}).get("plant", "arm"))
    _choice(plant, "plant", plants.names())
    cfg = defaults(plant)
    if user is not None:
        cfg = _merge(cfg, user, "")
    if overrides:
        cfg = _merge(cfg, overrides, "")
    return validate(cfg)


# -- ranges that can be simulated (docs/validation.md)

#: The magnitudes a physical quantity of the distribution may take: beyond them a float64
#: rollout of this arm at dt ~ 1e-3 s loses all precision or overflows to NaN.
PHYSICAL_MAX = 1e6
#: The smallest a positive quantity (the mass M, the input gains alpha_m, k_m) may be: the
#: accelerations scale with its inverse.
PHYSICAL_MIN = 1e-6
#: The largest weight or penalty of the cost: a batch's sum of weighted squared errors and its
#: gradient stay far from float64's 1.8e308.
WEIGHT_MAX = 1e9
#: The largest CMA-ES sigma0 and L-BFGS start_spread: a standard deviation in the unconstrained
#: (logarithmic) variables; e^100 is beyond any gain.
SPREAD_MAX = 100.0
#: Optimiser budgets (steps, iterations): the history keeps one row per step.
MAX_ITERATIONS = 10**6
#: The simulation's bounds on the arm length [m] (``dobjax.simulation.rollout``'s defaults): an
#: arm at or below MIN_LENGTH, or beyond MAX_LENGTH, counts as diverged.
MIN_LENGTH, MAX_LENGTH = 1e-3, 100.0
#: The most L-BFGS memory pairs and line-search trials.
MAX_LBFGS = 1000


def _within(r: Range, key: str, low: float, high: float, why: str) -> None:
    for v in (r.low, r.high):
        if not low <= v <= high:
            raise ConfigError(f"config key '{key}' = {v:g} is outside [{low:g}, {high:g}]: {why}")


def check_simulable(cfg: Config) -> None:
    """Every quantity within a range a float64 rollout can simulate, and every size within
    what the machine can run (:mod:`tuning.limits`; a step count beyond
    :data:`tuning.limits.MAX_STEPS` is refused, not run for hours)."""
    spec = plants.get(cfg.plant)
    dist = distribution(cfg)
    noise = noise_distribution(cfg)
    why = "beyond it a float64 rollout overflows or loses all precision"
    for f, r in zip(type(spec.nominal)._fields, dist.params, strict=True):
        low = PHYSICAL_MIN if f in spec.positive else 0.0
        _within(r, f"distribution.params.{f}", low, PHYSICAL_MAX, why)
    for key in ("amplitude_scale", "frequency_scale", "phase", "bias"):
        low = PHYSICAL_MIN if key == "frequency_scale" else -PHYSICAL_MAX
        _within(getattr(dist, key), f"distribution.{key}", low, PHYSICAL_MAX, why)
    for i, k in enumerate(spec.components):
        key = f"distribution.initial_offset.{k}"
        _within(dist.initial_offset[i], key, -PHYSICAL_MAX, PHYSICAL_MAX, why)
        if noise is not None:  # None: every deviation 0
            _within(noise.std[i], f"evaluation.measurement_noise.{k}", 0.0, PHYSICAL_MAX, why)
    # the arm's initial length, the reference's l_d(0) plus the offset: a range of which every
    # draw starts the arm out of bounds diverges in every scenario at t = 0 (a range partly out
    # of bounds is a way to test the divergence path: tests/test_evaluate.py)
    if cfg.plant == "arm":
        _check_arm_length(dist.initial_offset[spec.components.index("l")])
    _check_weights_and_budgets(cfg)


def _check_arm_length(off: Range) -> None:
    from dobjax.scenario import initial_state

    l_ref = float(initial_state(plants.get("arm").scenario())[2])
    if not l_ref + off.high > MIN_LENGTH:
        raise ConfigError(
            f"config key 'distribution.initial_offset.l' = {off.high:g} starts the arm at "
            f"{l_ref + off.high:g} m, at or below the {MIN_LENGTH:g} m at which the simulation "
            "stops it as diverged"
        )
    if not l_ref + off.low < MAX_LENGTH:
        raise ConfigError(
            f"config key 'distribution.initial_offset.l' = {off.low:g} starts the arm at "
            f"{l_ref + off.low:g} m, beyond the {MAX_LENGTH:g} m at which the simulation "
            "stops it as diverged"
        )


def _check_weights_and_budgets(cfg: Config) -> None:
    o = cfg.objective
    why = "the cost of a batch and its gradient would overflow float64"
    for i, w in enumerate(o.error_weights):
        key = f"objective.error_weights[{i}]"
        _within(Range(w, w, False), key, 0.0, WEIGHT_MAX, why)
    for k in ("control_weight", "smoothness_weight", "divergence_penalty"):
        v = getattr(o, k)
        _within(Range(v, v, False), f"objective.{k}", 0.0, WEIGHT_MAX, why)
    b = cfg.constraints.barrier
    _within(Range(b, b, False), "constraints.barrier", 0.0, WEIGHT_MAX, why)
    why = "a standard deviation of the logarithmic gains; e^100 is beyond any gain"
    sigma = cfg.cmaes.sigma0
    _within(Range(sigma, sigma, False), "cmaes.sigma0", 0.0, SPREAD_MAX, why)
    sp = cfg.lbfgs.start_spread
    _within(Range(sp, sp, False), "lbfgs.start_spread", 0.0, SPREAD_MAX, why)
    for key, v in (("optimizer.steps", cfg.optimizer.steps),
                   ("lbfgs.iterations", cfg.lbfgs.iterations)):  # fmt: skip
        if v > MAX_ITERATIONS:
            raise ConfigError(
                f"config key '{key}' = {v:g} is beyond the limit of {MAX_ITERATIONS:g} (the "
                "history keeps a row per step)"
            )
    q = cfg.lbfgs
    for key, why in (("memory", "the pairs of vectors L-BFGS keeps, allocated up front"),
                     ("linesearch_steps", "the trials of one line search")):  # fmt: skip
        v = getattr(q, key)
        if v > MAX_LBFGS:
            raise ConfigError(
                f"config key 'lbfgs.{key}' = {v:g} is beyond the limit of {MAX_LBFGS} ({why})"
            )
    limits.check_counts(cfg)
