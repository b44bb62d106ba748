"""The program cache (tuning.programs): a loaded program is the traced one, keyed by what
decides it, and a bad file is never trusted."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tuning import programs


class Pair(NamedTuple):
    a: jax.Array
    b: jax.Array


def make_fn(counter):
    def f(p: Pair, x):
        counter.append(1)  # runs once per trace
        return {"sum": p.a + jnp.sin(x), "prod": p.b * x}, jnp.sum(x)

    return jax.jit(f)


ARGS = (Pair(jnp.arange(3.0), jnp.ones(3)), jnp.linspace(0.0, 1.0, 3))


def test_a_loaded_program_gives_the_traced_result_without_tracing(tmp_path):
    traces = []
    first = programs.cached_jit(make_fn(traces), ARGS, key={"job": "t"}, folder=tmp_path)
    assert len(traces) == 1 and len(list(tmp_path.glob("*.jaxprog"))) == 1
    again = []
    second = programs.cached_jit(make_fn(again), ARGS, key={"job": "t"}, folder=tmp_path)
    assert again == []  # loaded from the file, not traced
    want = make_fn([])(*ARGS)
    for run in (first, second):
        got = run(*ARGS)
        assert jax.tree.structure(got) == jax.tree.structure(want)
        for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(g, w)


def test_feeding_the_outputs_back_compiles_once(tmp_path, caplog):
    """A loop that feeds a step's outputs back in (as dobjax tune does) compiles the step once.

    The exported call returns committed arrays, so fresh (uncommitted) arguments at the first
    call were another signature to jit: every cold ``dobjax tune`` compiled its step twice."""

    @jax.jit
    def step(p: Pair):
        return Pair(p.a + 1.0, p.b * 0.5)

    run = programs.cached_jit(step, (ARGS[0],), key={"job": "loop"}, folder=tmp_path)
    with jax.log_compiles(True):
        p = run(Pair(jnp.arange(3.0), jnp.ones(3)))  # uncommitted, as a fresh state is
        first = [r for r in caplog.records if "Compiling" in r.getMessage()]
        caplog.clear()
        for _ in range(2):
            p = run(p)
        again = [r for r in caplog.records if "Compiling" in r.getMessage()]
    assert first, "the first call should compile (is jax_log_compiles logging?)"
    assert again == [], [r.getMessage() for r in again]
    np.testing.assert_array_equal(p.a, jnp.arange(3.0) + 3.0)


@pytest.mark.parametrize("cached", [True, False], ids=["cache folder", "no cache folder"])
def test_compiler_options_reach_the_compile(tmp_path, monkeypatch, cached):
    """The options are XLA's for both the loaded program and the function itself: a valid one
    gives the same result, one XLA does not know fails the compile."""
    folder = tmp_path if cached else None
    if not cached:
        monkeypatch.setattr(programs, "default_folder", lambda: None)
    good = programs.cached_jit(
        make_fn([]), ARGS, key={"job": "t"}, folder=folder,
        compiler_options={"xla_cpu_use_fusion_emitters": False},
    )  # fmt: skip
    np.testing.assert_array_equal(good(*ARGS)[0]["prod"], ARGS[0].b * ARGS[1])
    bad = programs.cached_jit(
        make_fn([]), ARGS, key={"job": "u"}, folder=folder,
        compiler_options={"xla_no_such_option": True},
    )  # fmt: skip
    with pytest.raises(Exception, match="xla_no_such_option"):
        bad(*ARGS)


def test_another_key_or_shape_is_another_program(tmp_path):
    programs.cached_jit(make_fn([]), ARGS, key={"job": "t"}, folder=tmp_path)
    traces = []
    programs.cached_jit(make_fn(traces), ARGS, key={"job": "u"}, folder=tmp_path)
    longer = (Pair(jnp.arange(4.0), jnp.ones(4)), jnp.ones(4))
    programs.cached_jit(make_fn(traces), longer, key={"job": "t"}, folder=tmp_path)
    assert len(traces) == 2 and len(list(tmp_path.glob("*.jaxprog"))) == 3


def test_a_corrupt_file_is_traced_again_and_replaced(tmp_path):
    programs.cached_jit(make_fn([]), ARGS, key={"job": "t"}, folder=tmp_path)
    (path,) = tmp_path.glob("*.jaxprog")
    path.write_bytes(b"not a program")
    traces = []
    run = programs.cached_jit(make_fn(traces), ARGS, key={"job": "t"}, folder=tmp_path)
    assert len(traces) == 1
    np.testing.assert_array_equal(run(*ARGS)[1], jnp.sum(ARGS[1]))
    assert path.read_bytes() != b"not a program"


def test_arguments_of_another_structure_are_refused(tmp_path):
    run = programs.cached_jit(make_fn([]), ARGS, key={"job": "t"}, folder=tmp_path)
    with pytest.raises(TypeError, match="structure"):
        run(ARGS[0], (ARGS[1],))


def test_no_cache_folder_means_the_function_itself(monkeypatch):
    """Without a cache folder nothing is exported: the function runs as it is (one trace),
    compiled ahead by ``compile`` or at its first call."""
    monkeypatch.setattr(programs, "default_folder", lambda: None)
    traces = []
    run = programs.cached_jit(make_fn(traces), ARGS, key={"job": "t"})
    run.compile(*ARGS)
    out = run(*ARGS)
    want = make_fn([])(*ARGS)
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(a, b)
    assert len(traces) == 1


def test_compile_ahead_gives_the_same_results(tmp_path):
    traces = []
    run = programs.cached_jit(make_fn(traces), ARGS, key={"job": "ahead"}, folder=tmp_path)
    before = run(*ARGS)
    run.compile(*ARGS)
    after = run(*ARGS)
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after), strict=True):
        np.testing.assert_array_equal(a, b)


def test_the_code_digest_changes_with_the_source(tmp_path, monkeypatch):
    base = programs.code_digest()
    assert len(base) == 64 and base == programs.code_digest()
    seen = {}
    monkeypatch.setattr(programs, "code_digest", lambda: "other code")
    run = programs.cached_jit(make_fn(seen.setdefault("t", [])), ARGS, key={}, folder=tmp_path)
    run(*ARGS)
    monkeypatch.setattr(programs, "code_digest", lambda: base)
    programs.cached_jit(make_fn(seen["t"]), ARGS, key={}, folder=tmp_path)
    assert len(seen["t"]) == 2  # the same key under other code is traced again
