"""Gain-set files (JSON): what ``dobjax tune`` writes and ``--gains`` / ``--init`` read.

A file holds the controller, its gains as named plain numbers, the derived P and K_o for the
DOB, the full config and seed, package versions, a summary of the cost history, and held-out
metrics of the starting and the tuned gains. ``"variables"`` stores the unconstrained
parameterisation exactly (``tuning.parameterisation``), from which the gains are rebuilt.
"""

from __future__ import annotations

import platform
from importlib import metadata
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tuning import io, plants, registry
from tuning import parameterisation as pz
from tuning.errors import UserError

FORMAT = "dobjax-gainset/1"


class GainSetError(UserError, ValueError):
    """A gain-set file that cannot be used; the message names the file and the problem."""


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("dobjax", "jax", "jaxlib", "optax", "numpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def variables_to_json(z) -> dict[str, Any]:
    return {k: np.asarray(v).tolist() for k, v in z._asdict().items()}


def describe_gains(controller: str, gains, plant: str = "arm") -> dict[str, Any]:
    """Named plain numbers for a gains pytree, and what the controller's parameterisation
    derives from them (``Parameterisation.derived``: the DOB's Q per axis, P and K_o)."""
    param = pz.for_controller(controller, plant)
    named = {k: (float(v) if np.ndim(v) == 0 else v) for k, v in param.names(gains).items()}
    out: dict[str, Any] = {"gains": named}
    if param.derived is not None:
        more, derived = param.derived(gains)
        out["gains"].update(more)
        out["derived"] = derived
    return out


def write(path, document: dict[str, Any]) -> Path:
    document = {"format": FORMAT, **document, "versions": versions()}
    return io.write_text_atomic(Path(path), io.dumps_strict(document, indent=2) + "\n")


def read(path, *, expect_controller: str | None = None, expect_plant: str | None = None):
    """Reads a gain-set file; returns ``(controller, variables, gains, document)``.

    The file's plant is its ``"plant"`` (the arm where there is none, as in files written
    before plants were an argument); ``expect_plant`` refuses another."""
    p = Path(path)
    doc = io.read_json(p, "gain file", GainSetError)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise GainSetError(f"gain file '{p}' is not a dobjax gain set (format {FORMAT})")
    controller = doc.get("controller")
    plant = doc.get("plant", "arm")
    try:
        plants.get(plant)
    except UserError as e:  # a URDF robot's file gone or changed: its own line
        raise GainSetError(f"gain file '{p}': {e}") from None
    except ValueError:
        raise GainSetError(
            f"gain file '{p}' names an unknown plant {plants.describe(plant)}"
        ) from None
    if expect_plant is not None and not plants.same(plant, expect_plant):
        raise GainSetError(
            f"gain file '{p}' holds gains for plant {plants.describe(plant)}, not "
            f"{plants.describe(expect_plant)}"
        )
    _check_recorded_task(doc, p, plant)
    try:
        param = pz.for_controller(controller, plant)
    except ValueError:
        raise GainSetError(f"gain file '{p}' names an unknown controller {controller!r}") from None
    if expect_controller is not None and controller != expect_controller:
        raise GainSetError(
            f"gain file '{p}' holds gains for {controller!r}, not for {expect_controller!r}"
        )
    try:
        template = param.from_gains(registry.paper_gains(controller, plant))
    except ValueError:
        raise GainSetError(
            f"gain file '{p}': controller {controller!r} is not available for plant "
            f"{plants.describe(plant)}"
        ) from None
    raw = doc.get("variables")
    if not isinstance(raw, dict) or set(raw) != set(template._fields):
        raise GainSetError(f"gain file '{p}' has malformed 'variables' for {controller!r}")
    fields = {}
    for k, ref in template._asdict().items():
        if not _numeric(raw[k]):  # numpy would read "1.5" and true as numbers
            raise GainSetError(f"gain file '{p}': variables.{k} is not numeric")
        try:
            v = jnp.asarray(np.asarray(raw[k], dtype=float))
        except (TypeError, ValueError, OverflowError):
            raise GainSetError(f"gain file '{p}': variables.{k} is not numeric") from None
        if v.shape != ref.shape:
            raise GainSetError(
                f"gain file '{p}': variables.{k} has shape {v.shape}, expected {ref.shape}"
            )
        if not bool(jnp.all(jnp.isfinite(v))):
            raise GainSetError(f"gain file '{p}': variables.{k} is not finite")
        fields[k] = v
    z = type(template)(**fields)
    gains = param.to_gains(z)
    if not all(bool(jnp.all(jnp.isfinite(v))) for v in jax.tree.leaves(gains)):
        raise GainSetError(f"gain file '{p}': its variables give gains that are not finite")
    return controller, z, gains, doc


def _check_recorded_task(doc: dict, p: Path, plant) -> None:
    """The task of the file's recorded config, if it has one, checked as a config's task is
    (:func:`tuning.tasks.check_recorded`; its sample files are read only where the task is run,
    by ``dobjax reproduce``)."""
    recorded = doc.get("config")
    if not isinstance(recorded, dict) or "task" not in recorded:
        return
    from tuning import tasks

    try:
        tasks.check_recorded(recorded["task"], len(plants.get(plant).axes), GainSetError)
    except GainSetError as e:
        raise GainSetError(f"gain file '{p}': its recorded {e}") from None


def _numeric(v, depth: int = 0) -> bool:
    """A number (not a boolean) or nested lists of numbers, a few levels deep at most."""
    if isinstance(v, list):
        return depth < 4 and all(_numeric(x, depth + 1) for x in v)
    return isinstance(v, int | float) and not isinstance(v, bool)
