"""Job configuration: embedded defaults, a JSON file merged over them, and strict validation.

Every key is declared once, in :mod:`tuning.schema` (its default, type, range or choices and
description); :func:`load` merges a file and overrides over those defaults, walks the
declarations (:func:`tuning.schema.walk`) and then runs the checks that relate several keys
(:data:`CROSS_CHECKS`), and returns the typed, frozen :class:`~tuning.schema.Config` with every
leaf parsed once into its domain type. The defaults and what files record are its JSON form
(:meth:`~tuning.schema.Config.to_dict`). Every problem is a :class:`ConfigError` whose one-line
message names the offending key. A range is written as a number (fixed), ``[low, high]``
(uniform) or ``{"low": .., "high": .., "log": true}`` (log-uniform).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from dobjax.sampling import NoiseDistribution, Range, ScenarioDistribution, WaypointTask
from tuning import io, limits, methods, plants, registry, schema, tasks
from tuning.parameterisation import MAX_POLE_PERIOD, MAX_POLE_STEP
from tuning.schema import (  # noqa: F401  (re-exported: the names other modules read here)
    AGGREGATES,
    CHECKPOINTS,
    MAX_INT,
    MAX_ITERATIONS,
    METHODS,
    PHYSICAL_MAX,
    PHYSICAL_MIN,
    SCHEDULES,
    SPREAD_MAX,
    WEIGHT_MAX,
    Config,
    ConfigError,
    freeze,
    parse_range,
)

CONTROLLERS = registry.NAMES

#: Default integration step per controller [s] (:data:`tuning.registry.CONTROLLERS` says why).
DEFAULT_DT = {name: entry.dt for name, entry in registry.CONTROLLERS.items()}

#: The simulation's bounds on the arm length [m] (:mod:`tuning.plants`, the arm's check).
MIN_LENGTH, MAX_LENGTH = plants.MIN_LENGTH, plants.MAX_LENGTH


def defaults(plant: str = "arm") -> dict[str, Any]:
    """The embedded defaults for the plant of that name (:mod:`tuning.plants`), from the
    declarations of :mod:`tuning.schema`."""
    return schema.defaults(plant)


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
        # an object with a "kind" (the task's) and the plant are replaced whole, not merged
        whole = (path == "" and k == "plant") or (isinstance(base[k], dict) and "kind" in base[k])
        if isinstance(base[k], dict) and not _is_range_dict(base[k]) and not whole:
            if not isinstance(v, dict):
                raise ConfigError(f"config key '{key}' must be an object")
            out[k] = _merge(base[k], v, key + ".")
        else:
            out[k] = v
    return out


def _is_range_dict(v) -> bool:
    return schema.is_range_dict(v)


def validate(cfg: dict) -> Config:
    """Checks every value of a merged config (its JSON form, which it completes in place: the
    controller's dt, whole numbers as ints); returns it as a :class:`Config` or raises
    ConfigError. Each key against its declaration (:func:`tuning.schema.parse`), then the
    checks between keys (:data:`CROSS_CHECKS`)."""
    config = schema.parse(cfg)
    for check in CROSS_CHECKS:
        check(config)
    return config


# -- the checks between keys, in the order they run (after every key has passed its own)


def _seeds(cfg: Config) -> None:
    """Seeds within what every random-number generator takes (:func:`tuning.limits.check_seed`)."""
    limits.check_seed(cfg.seed, "config key 'seed'")
    limits.check_seed(cfg.evaluation.seed, "config key 'evaluation.seed'")


def _controller_on_plant(cfg: Config) -> None:
    if not registry.available(cfg.controller, cfg.plant):
        raise ConfigError(
            f"config key 'controller': {cfg.controller!r} is not available for plant "
            f"{plants.describe(cfg.plant)} (the adaptive controller's regressor is the arm's, "
            "Eq. 7)"
        )


def _steps(cfg: Config) -> None:
    """A whole number of steps dt per rollout, at most :data:`tuning.limits.MAX_STEPS`."""
    s = cfg.simulation
    ratio = s.horizon / s.dt
    if not ratio <= limits.MAX_STEPS:  # before round(): inf has no whole number of steps
        raise ConfigError(
            f"config keys 'simulation.horizon' / 'simulation.dt' = {s.horizon:g} / "
            f"{s.dt:g} give {ratio:.3g} steps per rollout, beyond the limit of "
            f"{limits.MAX_STEPS:g}"
        )
    n = round(ratio)
    if abs(n * s.dt - s.horizon) > 1e-9 * s.horizon:
        raise ConfigError("config key 'simulation.horizon' is not a whole number of steps dt")


def _step_resolves_max_pole(cfg: Config) -> None:
    dt, max_pole = cfg.simulation.dt, cfg.constraints.max_pole
    if max_pole * dt > MAX_POLE_STEP:
        raise ConfigError(
            f"config key 'simulation.dt' = {dt:g} s does not resolve 'constraints.max_pole' "
            f"= {max_pole:g} 1/s (|pole| dt = {max_pole * dt:.3g} > {MAX_POLE_STEP}): use "
            f"dt <= {MAX_POLE_STEP / max_pole:.3g} s or a smaller max_pole"
        )


def _control_period(cfg: Config) -> None:
    """The sampled-data controller's period and delay (docs/deployment.md)."""
    s, max_pole = cfg.simulation, cfg.constraints.max_pole
    period = s.control_period
    if period is not None:
        m = round(period / s.dt)
        if m < 1 or abs(m * s.dt - period) > 1e-9 * period:
            raise ConfigError(
                f"config key 'simulation.control_period' = {period:g} s is not a whole number "
                f"of steps simulation.dt = {s.dt:g} s"
            )
        if max_pole * period > MAX_POLE_PERIOD + 1e-12:
            raise ConfigError(
                f"config key 'simulation.control_period' = {period:g} s is too slow for "
                f"'constraints.max_pole' = {max_pole:g} 1/s (|pole| T = {max_pole * period:.3g}"
                f" > {MAX_POLE_PERIOD}): use constraints.max_pole <= "
                f"{MAX_POLE_PERIOD / period:.4g} 1/s or a shorter period"
            )
    if s.control_delay and period is None:
        raise ConfigError(
            "config key 'simulation.control_delay' needs 'simulation.control_period' (a delay "
            "of the sampled-data controller)"
        )


def _task(cfg: Config) -> None:
    """The horizon covers the task (its jitter included), the jitter keeps the waypoints in
    order and has something to jitter (docs/tasks.md)."""
    ref, terms = cfg.parsed["task.reference"], cfg.parsed["task.disturbance"]
    jitter = cfg.parsed["distribution.task"]
    moves_wp = (jitter.waypoint_time, jitter.waypoint_position) != (Range(0.0, 0.0),) * 2
    moves_steps = (jitter.step_time, jitter.step_value_scale) != (Range(0.0, 0.0), Range(1.0, 1.0))
    if moves_wp and not isinstance(ref, tasks.Waypoints):
        raise ConfigError(
            "config keys 'distribution.task.waypoint_*' jitter waypoints, but 'task.reference' "
            "has none"
        )
    if moves_steps and not any(isinstance(t, tasks.StepsSpec) for t in terms):
        raise ConfigError(
            "config keys 'distribution.task.step_*' jitter steps, but 'task.disturbance' has none"
        )
    wt = jitter.waypoint_time
    if isinstance(ref, tasks.Waypoints):
        gaps = [b - a for a, b in zip(ref.times, ref.times[1:], strict=False)]
        if not (min(gaps[1:], default=math.inf) > wt.high - wt.low and gaps[0] + wt.low > 0):
            raise ConfigError(
                f"config key 'distribution.task.waypoint_time' = [{wt.low:g}, {wt.high:g}] can "
                f"reorder the waypoints (their least gap is {min(gaps):g} s): use a narrower range"
            )
    end = tasks.end_time(ref, terms)
    if isinstance(ref, tasks.Waypoints):
        end = max(end, ref.times[-1] + max(wt.high, 0.0))
    if any(isinstance(t, tasks.StepsSpec) for t in terms):
        steps_end = max(max(t.times) for t in terms if isinstance(t, tasks.StepsSpec))
        end = max(end, steps_end + max(jitter.step_time.high, 0.0))
    if end > cfg.simulation.horizon + 1e-12:
        raise ConfigError(
            f"config key 'simulation.horizon' = {cfg.simulation.horizon:g} s does not cover the "
            f"task, which runs to t = {end:g} s (its jitter included)"
        )


def _task_in_region(cfg: Config) -> None:
    """The task's reference stays in the plant's valid region (:func:`tuning.tasks.check_config`:
    its path, at the waypoints' jitter extremes too): a rollout outside would count as diverged."""
    tasks.check_config(cfg, ConfigError)


def _plant_checks(cfg: Config) -> None:
    """The plant's own checks of the distribution (:attr:`tuning.plants.PlantSpec.checks`: the
    arm's initial length)."""
    dist = distribution(cfg)
    for check in plants.get(cfg.plant).checks:
        problem = check(dist)
        if problem is not None:
            raise ConfigError(problem)


def check_simulable(cfg: Config) -> None:
    """The plant's checks of the distribution, and every size within what the machine can run
    (:mod:`tuning.limits`; a step count beyond :data:`tuning.limits.MAX_STEPS` is refused, not
    run for hours). The ranges a float64 rollout can simulate are the keys' own
    (:mod:`tuning.schema`)."""
    _plant_checks(cfg)
    limits.check_counts(cfg)


def _goals(cfg: Config) -> None:
    """A goal's metric is one the loop has: the share of time at the limit needs
    ``actuator.limit``."""
    from tuning import goals

    for i, g in enumerate(cfg.parsed["goals"]):
        if g.metric in goals.NEEDS_LIMIT and cfg.actuator.limit is None:
            raise ConfigError(
                f"config key 'goals[{i}].metric' = \"{g.metric}\" needs 'actuator.limit': the "
                "loop has no limit to saturate at"
            )
    c = cfg.certificate
    limits.check_seed(c.seed, "config key 'certificate.seed'")
    for name, used in (("seed", cfg.seed), ("the held-out seed, seed + 1", cfg.seed + 1)):
        if c.seed == used:
            raise ConfigError(
                f"config key 'certificate.seed' = {c.seed} is {name}: the certificate needs "
                "scenarios that neither the training nor the held-out batch used"
            )
    from tuning import certificate

    for i, g in enumerate(cfg.parsed["goals"]):
        if g.stat == "quantile" and certificate.allowed_violations(
            g.alpha, c.scenarios, c.confidence
        ) < 0:  # fmt: skip
            need = certificate.scenarios_needed(g.alpha, c.confidence)
            raise ConfigError(
                f"config key 'certificate.scenarios' = {c.scenarios} can never certify "
                f"goals[{i}] (alpha {g.alpha:g}) at confidence {c.confidence:g}: even 0 "
                f"violations bound P(violation) by "
                f"{certificate.clopper_pearson_upper(0, c.scenarios, c.confidence):.3g} > "
                f"{1 - g.alpha:.3g}; use at least {need} scenarios"
            )


#: The checks between keys, called by :func:`validate` in this order.
def _robust_rounds(cfg: Config) -> None:
    """Robust rounds (:mod:`tuning.robust`) search as many worst cases as the batch has
    scenarios at most."""
    t = cfg.training
    if t.worst_case_rounds and t.worst_cases > t.batch:
        raise ConfigError(
            f"config key 'training.worst_cases' = {t.worst_cases} is more than the "
            f"training.batch of {t.batch} scenarios the search starts from"
        )


def _method(cfg: Config) -> None:
    """What the config's method cannot honour (its spec's check: goals it cannot keep, an
    aggregate it does not minimise; several starting points)."""
    spec = methods.get(cfg.optimizer.method)
    if cfg.training.starts > 1 and not spec.starts:
        raise ConfigError(
            f"config key 'training.starts' = {cfg.training.starts}: optimizer.method "
            f'"{spec.name}" runs from one start; use '
            + " or ".join(f'"{n}"' for n, m in methods.SPECS.items() if m.starts)
        )
    problem = spec.check(cfg)
    if problem is not None:
        raise ConfigError(f"config key 'optimizer.method' = \"{cfg.optimizer.method}\": {problem}")


CROSS_CHECKS: tuple[Callable[[Config], None], ...] = (
    _seeds,
    _controller_on_plant,
    _steps,
    _step_resolves_max_pole,
    _control_period,
    _task,
    _task_in_region,
    check_simulable,
    _goals,
    _robust_rounds,
    _method,
)


# -- the config's parts as the rest of tuning reads them: what was parsed once


def rollout_options(cfg: Config) -> dict[str, Any]:
    """The rollout keywords of the sampled-data controller and the actuator of a config
    (:func:`dobjax.simulation.rollout_summary`)."""
    s = cfg.simulation
    return {
        "control_period": None if s.control_period is None else float(s.control_period),
        "control_delay": int(s.control_delay),
        "input_limit": cfg.parsed["actuator.limit"],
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
    return cfg.actuator.observer_limit()


def training_noise_distribution(cfg: Config) -> NoiseDistribution | None:
    """The training (and held-out) measurement-noise distribution; None when every deviation
    is fixed at 0 (then the rollouts run without noise, exactly as before)."""
    return cfg.parsed["training.measurement_noise"]


def budget_key(method: str) -> tuple[str, str]:
    """Where a method's budget lives in the config (what ``--steps`` sets): its spec's."""
    return methods.get(method).budget


def budget(cfg: Config) -> int:
    """The budget of the config's method (:func:`budget_key`)."""
    section, key = budget_key(cfg.optimizer.method)
    return getattr(getattr(cfg, section), key)


def noise_distribution(cfg: Config) -> NoiseDistribution | None:
    """The evaluation's measurement-noise distribution; None when every deviation is fixed at 0
    (then the rollout runs without noise, exactly as before)."""
    return cfg.parsed["evaluation.measurement_noise"]


def distribution(cfg: Config) -> ScenarioDistribution:
    """The scenario distribution of a config, centred on the plant's default scenario (the
    paper's, for the arm): the ranges parsed once, the centre built at each call (its arrays
    take the precision JAX has then)."""
    dist = cfg.parsed["distribution"]
    ref, terms = cfg.parsed["task.reference"], cfg.parsed["task.disturbance"]
    centre = tasks.apply(plants.get(cfg.plant).scenario(), ref, terms)
    wp = None
    if isinstance(ref, tasks.Waypoints):  # the nominal waypoints the jitter moves
        wp = WaypointTask(ref.times, ref.positions, ref.profile)
    return dist._replace(centre=centre, task=dist.task._replace(waypoints=wp))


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
    schema.declaration("plant").check.parse(plant, "plant", schema.Context())
    cfg = defaults(plant)
    if user is not None:
        cfg = _merge(cfg, user, "")
    if overrides:
        cfg = _merge(cfg, overrides, "")
    valid = validate(cfg)
    if isinstance(valid.plant, Mapping):  # a URDF robot: what its file has that is not used
        from tuning import urdf

        urdf.print_notes(plants.get(valid.plant))
    return valid
