"""The op profiler behind the README's profile (benchmarks/profile.py): per-instruction times from
a JAX profiler trace, grouped by loop phase and kind."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from toolhelp import benchmark_module

opprofile = benchmark_module("opprofile")

TRIALS, STEPS = 3, 7


def _program():
    """TRIALS trials of STEPS steps with a top_k per step, and per trial a matrix product and a
    LAPACK inverse (whose pivot bookkeeping is a loop of its own, inside the trial loop)."""

    def trial(c, _):
        def step(x, _):
            v, _ = jax.lax.top_k(x, 5)
            return x * 0.999 + v.sum(), None

        x, _ = jax.lax.scan(step, c, None, length=STEPS)
        m = jnp.outer(x[0, :12], x[0, :12]) + jnp.eye(12)
        return x + (jnp.linalg.inv(m) @ m)[0].sum() * 1e-9, None

    return jax.jit(lambda x: jax.lax.scan(trial, x, None, length=TRIALS)[0])


def test_profile_counts_each_instruction_and_separates_step_from_trial():
    x = jnp.asarray(np.random.default_rng(0).normal(size=(4, 300)), jnp.float32)
    compiled = _program().lower(x).compile()
    seconds = opprofile.op_seconds(compiled, (x,))
    known = opprofile.instructions(compiled.as_text())
    topk = [n for n in seconds if known[n]["target"] == "TopK"]
    assert topk, "the top_k runtime call was not seen in the trace"
    assert sum(seconds[n][1] for n in topk) == TRIALS * STEPS  # once per step
    assert all(known[n]["loops"] == [TRIALS, STEPS] for n in topk)
    rows = opprofile.by_category(compiled, seconds, TRIALS, STEPS)
    where = {(r["phase"], r["kind"]) for r in rows}
    assert ("step", "k-NN selection") in where
    assert ("trial", "matrix products") in where
    assert ("trial", "LAPACK (factorisations, solves)") in where
    # the inverse and its pivot loop run once per trial: nothing of them counts as a step
    step_kinds = {k for p, k in where if p == "step"}
    assert step_kinds <= {"k-NN selection", "elementwise and reductions"}
    table = opprofile.format_table(rows, TRIALS, "ms")
    assert len(table.splitlines()) == 2 + len(rows)


def test_instructions_reads_opcode_target_op_name_and_loops():
    hlo = "\n".join(
        [
            "%body.1 (p: f32[4]) -> f32[4] {",
            "  %custom-call.1 = (f32[10,30]{1,0}, s32[10,30]{1,0}) custom-call(%x), "
            'custom_call_target="TopK", metadata={op_name="jit(program)/while/body/top_k"}',
            "}",
            "ENTRY %main.2 (a: f32[4]) -> f32[4] {",
            "  %while.3 = f32[4]{0} while(%a), condition=%cond.4, body=%body.1, "
            'backend_config={"known_trip_count":{"n":"7"}}',
            "}",
        ]
    )
    got = opprofile.instructions(hlo)["custom-call.1"]
    assert got == {
        "opcode": "custom-call",
        "target": "TopK",
        "op_name": "jit(program)/while/body/top_k",
        "computation": "body.1",
        "loops": [7],
    }
    assert opprofile.kind(got) == "k-NN selection"
    ffi = dict(got, target="vgbp_smallest_k_f32", op_name="jit(program)/while/body/ffi_call")
    assert opprofile.kind(ffi) == "k-NN selection"
    assert opprofile.kind(dict(ffi, target="vgbp_nearest_f32")) == "k-NN selection"  # the planner's
    assert opprofile.kind(dict(got, target="", op_name="jit(f)/lu/while/body/scatter")).startswith(
        "LAPACK"
    )
    assert opprofile.kind(dict(got, target="", op_name="jit(f)/trace_value")) == (
        "elementwise and reductions"
    )
