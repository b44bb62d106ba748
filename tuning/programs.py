"""Warm starts without tracing: jitted programs saved with ``jax.export`` beside JAX's cache.

JAX's persistent compilation cache skips XLA's compile of a program compiled before, but not the
Python tracing and the lowering that come first. For the tuning step (``value_and_grad`` through
a vmapped, checkpointed scan) those are most of a warm start (``dobjax bench``, README).
:func:`cached_jit` exports the program once (StableHLO, serialised by ``jax.export``) under a key
made of everything that decides it: the source of ``dobjax`` and ``tuning``, the versions of
jax, jaxlib, optax and numpy, the backend, the float64 flag, the caller's key (the config) and
the arguments' structure, shapes and dtypes. A later process with the same key loads the program
instead of tracing it, and its compile then comes from JAX's cache.

The programs sit in ``programs/`` under JAX's compilation cache folder, so turning that cache
off (``DOBJAX_CACHE_DIR=``) turns this one off too. A file that cannot be read is ignored and
written again.
"""

from __future__ import annotations

import functools
import hashlib
import json
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tuning.io import write_bytes_atomic

_FORMAT = 1  # bump when the file layout changes


def default_folder() -> Path | None:
    """``programs/`` under JAX's compilation cache folder, or ``None`` if that cache is off."""
    import jax

    cache = jax.config.jax_compilation_cache_dir
    return Path(cache) / "programs" if cache else None


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """SHA-256 of every Python source file of ``dobjax`` and ``tuning`` and of the versions of
    the libraries that shape a traced program."""
    from importlib import metadata

    import dobjax
    import tuning

    h = hashlib.sha256()
    for package in (dobjax, tuning):
        root = Path(package.__file__).parent
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root.parent)).encode())
            h.update(path.read_bytes())
    for dist in ("jax", "jaxlib", "optax", "numpy"):
        try:
            h.update(f"{dist}={metadata.version(dist)}".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{dist}=none".encode())
    return h.hexdigest()


def _digest(key: Any, leaves, in_tree) -> str:
    import jax

    doc = {
        "format": _FORMAT,
        "code": code_digest(),
        "backend": jax.default_backend(),
        "devices": [str(d.device_kind) for d in jax.local_devices()],
        "x64": bool(jax.config.jax_enable_x64),
        "key": key,
        "tree": str(in_tree),
        "args": [[list(x.shape), str(x.dtype)] for x in leaves],
    }
    text = json.dumps(doc, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _load(path: Path):
    import jax

    try:
        doc = pickle.loads(path.read_bytes())
        if doc.get("format") != _FORMAT:
            return None
        return doc["in_tree"], doc["out_tree"], jax.export.deserialize(doc["exported"])
    except Exception:  # a missing, truncated or foreign file: export again
        return None


def quick_compile_options() -> dict[str, Any]:
    """XLA options for programs whose compile outweighs their run: the tuning step at the
    tuner's batch sizes, and the single-scenario rollouts of ``dobjax reproduce``.

    On the CPU these select XLA's older fusion emitters. The newer ones (MLIR, one context per
    fused kernel) took 8.7 s to compile the tuning step, the older ones 5.0 s, and the step ran
    as fast or faster with the older ones (16 to 256 scenarios); ``dobjax reproduce`` went from
    44.1 to 32.0 s (README, Performance). They round a few results differently in the last bit.
    The batched forward rollouts keep XLA's defaults, under which they run 16 to 22% faster.
    """
    import jax

    return {"xla_cpu_use_fusion_emitters": False} if jax.default_backend() == "cpu" else {}


def _placements(exported, count: int) -> list:
    """Where each argument of a program exported for several devices goes: replicated over the
    first devices, as :func:`cached_jit` exports with its inputs' shardings unspecified; ``None``
    each for a one-device program. Such a program may only be called with its arguments on as
    many devices as it was exported for (``tuning.sharding.spread_batch`` spreads the tuning
    step over every core)."""
    import jax

    from tuning import sharding

    if exported.nr_devices <= 1:
        return [None] * count
    mesh = sharding.mesh(jax.local_devices()[: exported.nr_devices])
    return [sharding.replicated(mesh)] * count


def cached_jit(
    fn: Callable,
    args: tuple,
    *,
    key: Any,
    folder: Path | None = None,
    compiler_options: dict[str, Any] | None = None,
) -> Callable:
    """``fn`` (a jitted function) for arguments shaped like ``args``, loaded from or saved to
    the program cache under ``key`` (JSON-able: what, besides the code, decides the program).

    The returned function takes arguments with the structure, shapes and dtypes of ``args`` and
    returns what ``fn`` returns (with no cache folder, what ``fn`` jitted does); its
    ``compile(*args)`` compiles it ahead of the first call, so that a caller can time the
    compile apart from the run. ``compiler_options``
    are XLA's options for compiling the program (given here, not to ``fn``'s ``jax.jit``: options
    apply to a top-level jit only, and an exported program does not keep them).
    """
    import jax

    folder = default_folder() if folder is None else Path(folder)
    if folder is None:
        return _ahead(jax.jit(fn, compiler_options=compiler_options) if compiler_options else fn)
    leaves, in_tree = jax.tree.flatten(args)
    path = folder / f"{_digest(key, leaves, in_tree)}.jaxprog"
    loaded = _load(path) if path.exists() else None
    if loaded is not None and loaded[0] == in_tree:
        _, out_tree, exported = loaded
    else:
        trees = {}

        def flat(*xs):
            out, trees["out"] = jax.tree.flatten(fn(*jax.tree.unflatten(in_tree, xs)))
            return out

        exported = jax.export.export(jax.jit(flat))(*leaves)
        out_tree = trees["out"]
        doc = {"format": _FORMAT, "in_tree": in_tree, "out_tree": out_tree,
               "exported": exported.serialize()}  # fmt: skip
        try:
            folder.mkdir(parents=True, exist_ok=True)
            write_bytes_atomic(path, pickle.dumps(doc))
        except OSError:
            pass  # a read-only cache: this process still runs, the next one traces again
    call = jax.jit(exported.call, compiler_options=compiler_options)
    placements = _placements(exported, len(leaves))

    def commit(x, placement):
        # The exported call returns arrays committed to their device; an uncommitted argument
        # (a fresh jnp array) is another signature to jit, so a loop that feeds the outputs
        # back would compile the program a second time. Commit every argument where it is, or,
        # for a program exported for several devices, where that program wants it.
        x = jax.numpy.asarray(x)
        if placement is not None:
            return jax.device_put(x, placement)
        return x if x.committed else jax.device_put(x, next(iter(x.devices())))

    compiled = {}

    def committed(a):
        xs, tree = jax.tree.flatten(a)
        if tree != in_tree:
            raise TypeError(f"arguments of structure {tree} where {in_tree} was cached")
        return list(map(commit, xs, placements))

    def run(*a):
        return jax.tree.unflatten(out_tree, compiled.get("exe", call)(*committed(a)))

    def ahead(*a):
        compiled["exe"] = call.lower(*committed(a)).compile()

    run.compile = ahead
    return run


def _ahead(jitted: Callable) -> Callable:
    """A jitted function with a ``compile(*args)`` that compiles it ahead of its first call
    (as :func:`cached_jit`'s functions have), so that a caller can time the compile apart."""
    compiled = {}

    def run(*a):
        return compiled.get("exe", jitted)(*a)

    def ahead(*a):
        compiled["exe"] = jitted.lower(*a).compile()

    run.compile = ahead
    return run


def batch_digest(batch) -> str:
    """SHA-256 of a batch's arrays: the tuner's programs close over their training batch, so
    the program cache keys on it beside the config (a robust round tunes one config on a larger
    batch)."""
    import jax
    import numpy as np

    h = hashlib.sha256()
    for leaf in jax.tree.leaves(batch):
        a = np.asarray(leaf)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()
