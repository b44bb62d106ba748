"""One driver for every tuner: a method is an init/step pair over a state, the driver runs it.

A tuning method (L-BFGS :class:`tuning.methods.lbfgs.Tuner`, Adam
:class:`tuning.methods.adam.Tuner`, CMA-ES :class:`tuning.methods.cmaes.Tuner`, the epigraph
:class:`tuning.methods.epigraph.Tuner`: the specs of :mod:`tuning.methods`) implements
:class:`Method`, in the manner of optimistix's
``init`` / ``step`` / ``terminate``:

- ``compile()`` builds its programs (the driver times it: the summary's ``compile_s``);
- ``init() -> state`` is the state before the first step;
- ``step(state) -> (state, Step)`` takes one step (an L-BFGS iteration, an Adam step, a CMA-ES
  generation) and says what it did: the history row, the steps taken so far, the progress;
- ``done(state) -> reason | None`` says why the run is over, or ``None`` while it goes on;
- ``result(state) -> (z, summary)`` gives the variables to keep and the summary of the run;
- ``save(state) -> (arrays, meta)`` and ``load(arrays, meta) -> state`` write the state as
  numpy arrays and JSON and read it back exactly, so that a resumed run repeats the
  uninterrupted one bit for bit.

:func:`run` owns what is common: the compile timing, the checkpoint every
``checkpoint_every`` steps and at the end, ``--resume`` (refusing a checkpoint of another
config or start), the progress reports, ``stop_after``, the history rows (each with its
``wall_s`` since the start, compile excluded) and the summary. A checkpoint is one ``.npz``
layout for every method: a JSON ``meta`` entry (the fingerprint, the method, the history, the
wall time so far and the method's own JSON) beside the method's arrays, written atomically.
"""

from __future__ import annotations

import io as _io
import json
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np

from tuning import io
from tuning.errors import UserError

#: The checkpoint layout (``meta["format"]``).
FORMAT = "dobjax-checkpoint/1"
#: The prefix of the method's arrays in a checkpoint.
_ARRAY = "state."


class InfeasibleStart(UserError, ValueError):  # noqa: N818 - reads as the message
    """The starting gains violate a constraint (no K_o, or a pole too fast for the step), or
    the cost cannot be evaluated there."""


class CheckpointError(UserError, ValueError):
    """A checkpoint (``--resume``) that cannot be read; the message names the file."""


class Step(NamedTuple):
    """What one step of a method did.

    ``row`` is its history row (the driver adds ``wall_s``); ``count`` the steps taken so far
    (what ``checkpoint_every`` and ``stop_after`` count); ``done`` the progress so far, in the
    units of the method's ``total`` (CMA-ES counts rollouts); ``text`` what the progress line
    shows beside it.
    """

    row: dict[str, Any]
    count: int
    done: int
    text: str


class Method(Protocol):
    """A tuner as :func:`run` drives it (see the module docstring)."""

    #: The method's name, as ``optimizer.method`` writes it.
    name: str
    #: The progress of a whole run, in the units of :attr:`Step.done`.
    total: int

    def compile(self) -> None: ...

    def init(self) -> Any: ...

    def step(self, state: Any) -> tuple[Any, Step]: ...

    def done(self, state: Any) -> str | None: ...

    def result(self, state: Any) -> tuple[Any, dict[str, Any]]: ...

    def save(self, state: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]: ...

    def load(self, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Any: ...


class Outcome(NamedTuple):
    """A finished run: the variables, the history rows, the summary (with ``compile_s``) and
    the reason it ended."""

    z: Any
    history: list[dict[str, Any]]
    summary: dict[str, Any]
    reason: str


class Saved(NamedTuple):
    """A checkpoint as read back."""

    method: str
    history: list[dict[str, Any]]
    wall_s: float
    meta: dict[str, Any]
    arrays: dict[str, np.ndarray]


def run(
    method: Method,
    *,
    checkpoint: Path,
    fingerprint: str,
    checkpoint_every: int,
    resume: bool = False,
    progress: Callable[[int, int, str], None] | None = None,
    stop_after: int | None = None,
) -> Outcome | None:
    """Runs ``method`` to its end; ``None`` when ``stop_after`` steps interrupted it.

    With ``resume`` and a checkpoint at ``checkpoint``, the run goes on from it (its history
    rows are kept as they were written); otherwise it starts from ``method.init()``. The state
    is written to ``checkpoint`` after every ``checkpoint_every``-th step and after the last.
    ``progress(done, total, text)`` is called after every step. ``stop_after`` ends the run
    after that many steps (counted from the start, not from the resume) without a result, as
    an interruption would, leaving the checkpoint.
    """
    # a checkpoint that cannot be resumed is refused before anything is compiled
    saved = load(checkpoint, fingerprint) if resume and checkpoint.exists() else None
    if saved is not None and saved.method != method.name:
        raise _foreign(checkpoint)
    tc = time.perf_counter()
    method.compile()
    compile_s = time.perf_counter() - tc
    t0 = time.perf_counter()
    if saved is not None:
        state = _read(checkpoint, lambda: method.load(saved.arrays, saved.meta))
        history = saved.history
        t0 -= saved.wall_s
    else:
        state, history = method.init(), []
    while (reason := method.done(state)) is None:
        state, step = method.step(state)
        history.append({**step.row, "wall_s": time.perf_counter() - t0})
        if progress is not None:
            progress(step.done, method.total, step.text)
        reason = method.done(state)
        if step.count % checkpoint_every == 0 or reason is not None:
            arrays, meta = method.save(state)
            save(checkpoint, method.name, fingerprint, history, time.perf_counter() - t0,
                 meta, arrays)  # fmt: skip
        if stop_after is not None and step.count >= stop_after and reason is None:
            return None
    z, summary = method.result(state)
    return Outcome(z, history, {**summary, "compile_s": compile_s}, reason)


def save(
    path: Path, method: str, fingerprint: str, history: list, wall_s: float, meta: dict,
    arrays: dict[str, np.ndarray],
) -> None:  # fmt: skip
    """Writes a checkpoint atomically (see the module docstring for the layout)."""
    doc = {"format": FORMAT, "method": method, "fingerprint": fingerprint, "wall_s": wall_s,
           "history": history, "state": meta}  # fmt: skip
    buf = _io.BytesIO()
    np.savez(buf, meta=np.asarray(json.dumps(doc)),
             **{_ARRAY + k: np.asarray(v) for k, v in arrays.items()})  # fmt: skip
    io.write_bytes_atomic(path, buf.getvalue())


def load(path: Path, fingerprint: str) -> Saved:
    """The checkpoint at ``path``. One of another config or start raises a :class:`UserError`;
    one that is not a readable checkpoint (truncated, not a zip, missing entries) a
    :class:`CheckpointError`, each naming the file."""

    def read():
        with np.load(path, allow_pickle=False) as data:
            doc = json.loads(str(data["meta"]))
            if doc.get("format") != FORMAT:
                raise KeyError("format")
            if doc["fingerprint"] != fingerprint:
                raise _foreign(path)
            arrays = {k[len(_ARRAY) :]: data[k] for k in data.files if k.startswith(_ARRAY)}
            return Saved(doc["method"], doc["history"], float(doc["wall_s"]), doc["state"],
                         arrays)  # fmt: skip

    return _read(path, read)


def _foreign(path: Path) -> UserError:
    return UserError(
        f"checkpoint '{path}' belongs to another config or start: remove it or drop --resume"
    )


def _read(path: Path, read: Callable[[], Any]) -> Any:
    """``read()``, with what a file that is not a readable checkpoint raises turned into a
    one-line :class:`CheckpointError` naming it."""
    try:
        return read()
    except UserError:
        raise
    except (OSError, EOFError, ValueError, KeyError, TypeError, IndexError, AttributeError,
            zipfile.BadZipFile, RecursionError) as e:  # fmt: skip
        what = (str(e).strip().splitlines() or [""])[0][:120]
        raise CheckpointError(
            f"checkpoint '{path}' cannot be read ({type(e).__name__}: {what}): remove it or "
            "drop --resume"
        ) from None


def array(arrays: dict[str, np.ndarray], name: str, like) -> np.ndarray:
    """``arrays[name]``, checked to have the shape of ``like``, for a method's ``load``: a
    mismatch raises a ``ValueError`` naming it, which the driver reports as a
    :class:`CheckpointError`."""
    v = arrays[name]
    if v.shape != np.shape(like):
        raise ValueError(f"{name} has shape {v.shape}, expected {np.shape(like)}")
    return v
