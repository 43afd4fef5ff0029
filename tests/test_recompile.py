"""No silent recompilation: one run traces and compiles its program once, and new values of the
traced hyperparameters reuse the compiled program.

How traces and compilations are counted, two independent ways that must agree:

* Python counters. ``runner.build`` looks up ``loop.run_keys`` (called once at the top of the
  program function) and ``loop.make_trial`` (whose trial function is the body of the trial scan)
  when it runs. The test replaces both with wrappers that increment a counter and delegate.
  Python code inside a jitted function runs only while JAX traces it, so the counters are the
  number of traces of the program and of the trial body. The second catches a retrace *inside* one
  program trace too, e.g. ``lax.scan`` tracing its body again because a weakly typed carry was
  promoted.
* ``jax.monitoring`` events. JAX records ``/jax/core/compile/jaxpr_trace_duration`` for every jit
  trace (``fun_name`` = the function's name, ``program``) and
  ``/jax/core/compile/backend_compile_duration`` for every XLA compilation (``jit(program)``); a
  listener counts those of the program. These are what ``jax.log_compiles`` logs.

Weak types: a weakly typed leaf (a Python scalar, or an array derived from one) is a different
abstract value from a strongly typed array of the same dtype, so a run whose hyperparameters were
built differently would retrace. ``test_hyperparameter_leaves_are_strong_float32_and_int32``
checks the leaves the program receives and the abstract signature it was traced with.
"""

from __future__ import annotations

import collections
import contextlib

import jax
import numpy as np
import pytest

from vgbp_jax import config, executables, loop, runner

NAME = "pendulum-vgbp-lstd"
TINY = {"seeds": 2, "trials": 2, "model.memory": 200, "model.neighbours": 10}
PROGRAM = "program"  # the name of the jitted function in runner.build

# New values for traced hyperparameters, same shapes: none of them may select a new program.
# Integer-valued TOML numbers for float settings check that the config coerces them to float32.
VARIANTS = {
    "gamma": {"gamma": 0.9},
    "critic.lambda": {"critic.lambda": 0.7},
    "explore.sigma": {"explore.sigma": 0.5},
    "explore.sigma-int": {"explore.sigma": 2},
    "critic.a0-int": {"critic.a0": 1},
    "explore.every": {"explore.every": 4},
    "model.scaling": {"model.scaling": [1.0, 0.2, 0.5]},
    "env.q": {"env.q": [4.0, 0.2]},
    "several": {"gamma": 0.95, "critic.lambda": 0.0, "explore.sigma": 0.0, "model.ridge": 1e-4},
}


@contextlib.contextmanager
def counting(monkeypatch):
    """Yield a Counter of program traces, trial-body traces and JAX's trace/compile events."""
    counts: collections.Counter = collections.Counter()

    run_keys, make_trial = loop.run_keys, loop.make_trial

    def counted_run_keys(seeds):
        counts["program traces"] += 1
        return run_keys(seeds)

    def counted_make_trial(env, agent, steps):
        trial = make_trial(env, agent, steps)

        def counted_trial(*args):
            counts["trial traces"] += 1
            return trial(*args)

        return counted_trial

    def listener(event: str, duration: float, **kwargs) -> None:
        name = str(kwargs.get("fun_name", ""))
        if event.endswith("/jaxpr_trace_duration") and name == PROGRAM:
            counts["jit traces"] += 1
        elif event.endswith("/backend_compile_duration") and name == f"jit({PROGRAM})":
            counts["xla compiles"] += 1

    monkeypatch.setattr(loop, "run_keys", counted_run_keys)
    monkeypatch.setattr(loop, "make_trial", counted_make_trial)
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield counts
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def _avals(tree) -> list[tuple]:
    return [(np.shape(x), np.dtype(x.dtype), _weak(x)) for x in jax.tree.leaves(tree)]


def _weak(x) -> bool:
    return bool(getattr(x, "weak_type", False))


def _leaf_names(tree) -> list[str]:
    return [jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_leaves_with_path(tree)]


@pytest.mark.parametrize("devices", [1, 2])
def test_one_run_traces_and_compiles_the_program_once(monkeypatch, devices):
    """One trace of the program, for any number of devices, and one XLA compile per device: each
    device runs its own compilation of the single-device program; they are lowered one after
    another, so the later ones reuse the first's trace (lowered in two threads at once, both
    traced)."""
    cfg = config.load(NAME, {**TINY, "devices": devices})
    monkeypatch.setattr(executables, "_root", None)  # no store (an earlier test may have one on)
    with counting(monkeypatch) as counts:
        res = runner.run(cfg)
    assert np.all(np.isfinite(res.returns))
    assert dict(counts) == {
        "program traces": 1,
        "trial traces": 1,
        "jit traces": 1,
        "xla compiles": devices,
    }


def _tiny() -> tuple[dict, dict]:
    """The tiny configuration (one device) and its static settings, as ``run`` makes them."""
    cfg = config.load(NAME, {**TINY, "devices": 1})
    static = config.static_settings(cfg)
    return cfg, static


def test_new_hyperparameter_values_reuse_the_program(monkeypatch):
    cfg, static = _tiny()
    seeds = np.arange(2, dtype=np.uint32)
    with counting(monkeypatch) as counts:
        prog = runner.build(static)
        hp0 = prog.place(runner.batch_hp(cfg, 2))
        compiled = prog.fn.trace(seeds, hp0).lower().compile()
        base = np.asarray(compiled(seeds, hp0)[0])
        jitted = np.asarray(prog.fn(seeds, hp0)[0])  # the jit call path reuses the AOT executable
        first = dict(counts)
        assert first == {"program traces": 1, "trial traces": 1, "jit traces": 1, "xla compiles": 1}
        changed = []
        for overrides in VARIANTS.values():
            hp = prog.place(runner.batch_hp(config.load(NAME, {**TINY, **overrides}), 2))
            assert _avals(hp) == _avals(hp0), overrides
            prog.fn.trace(seeds, hp)  # a trace-cache hit: no new trace
            out = np.asarray(compiled(seeds, hp)[0])  # the AOT executable rejects other avals
            assert np.array_equal(np.asarray(prog.fn(seeds, hp)[0]), out)
            changed.append(not np.array_equal(out, base))
        assert dict(counts) == first, "a new hyperparameter value retraced or recompiled"
    np.testing.assert_array_equal(jitted, base)
    assert all(changed), [n for n, c in zip(VARIANTS, changed, strict=True) if not c]


def test_hyperparameter_leaves_are_strong_float32_and_int32():
    cfg, static = _tiny()
    prog = runner.build(static)
    seeds = np.arange(2, dtype=np.uint32)
    hp = prog.place(runner.batch_hp(cfg, 2))
    names = _leaf_names(hp)
    leaves = jax.tree.leaves(hp)
    not_arrays = [n for n, x in zip(names, leaves, strict=True) if not hasattr(x, "dtype")]
    assert not not_arrays, f"Python scalars (weakly typed) among the traced leaves: {not_arrays}"
    weak = [n for n, x in zip(names, leaves, strict=True) if _weak(x)]
    assert not weak, f"weakly typed hyperparameter leaves: {weak}"
    dtypes = {n: np.dtype(x.dtype) for n, x in zip(names, leaves, strict=True)}
    bad = {n: str(d) for n, d in dtypes.items() if d not in (np.float32, np.int32)}
    assert not bad, f"hyperparameter leaves neither float32 nor int32: {bad}"
    assert dtypes["['explore']['every']"] == np.int32
    assert dtypes["['gamma']"] == np.float32
    assert all(np.shape(x)[:1] == (2,) for x in leaves)  # every leaf has the run axis

    # The abstract signature the program is traced with: strong types in, and out.
    traced = prog.fn.trace(seeds, hp)
    in_avals = traced.jaxpr.in_avals
    assert [a.weak_type for a in in_avals] == [False] * len(in_avals)
    assert in_avals[0].dtype == np.uint32
    out_weak = [
        n
        for n, a in zip(_leaf_names(traced.out_info), jax.tree.leaves(traced.out_info), strict=True)
        if getattr(a, "weak_type", False)
    ]
    assert not out_weak, f"weakly typed program outputs (final state leaves): {out_weak}"
