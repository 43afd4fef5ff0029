"""Where the time of a compiled program goes, op by op, on XLA:CPU.

``op_seconds(compiled, args)`` executes a compiled program once under the JAX profiler, reads the
per-op events of the trace (XLA:CPU records one per executed HLO instruction, inside loops too)
and adds up each instruction's time. ``by_category`` then groups the instructions by where they
sit in the program (inside the step loop, or once per trial) and by what they are, from the HLO
metadata that names the JAX operation each instruction came from. Where: ``step`` for an
instruction inside the loop over a trial's steps, found from the HLO's nesting of ``while`` loops
and their trip counts; ``trial`` for the rest. What:

- ``k-NN selection``: the selection of the K nearest samples of an LLR memory, by the compiled
  kernels of ``vgbp_jax.native`` (FFI calls: the selection, and the planner's whole search) or by
  ``lax.top_k`` (an XLA:CPU runtime call that partially sorts the N values of each row);
- ``LAPACK``: factorisations and triangular solves (``jnp.linalg``);
- ``matrix products``: dots, including the fused ones XLA:CPU hands to YNNPACK;
- ``memory gather / scatter``: reading neighbours out of, and writing samples into, the memories;
- ``elementwise and reductions``: every other fused kernel (distances, features, the RK4 step ...).

This is a measurement tool (``python benchmarks/profile.py``, the README's profile), not part of a
run. The profiler adds a little time to every op, so shares are what to read, not absolute times.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import tempfile
from typing import Any

import jax

CONTROL_FLOW = ("while", "conditional", "call", "tuple", "get-tuple-element", "parameter")
_INSTRUCTION = re.compile(r"^\s+(?:ROOT )?%(\S+) = .*?\b([a-z][\w-]*)\(")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_TARGET = re.compile(r'custom_call_target="([^"]*)"')
_CALLS = re.compile(
    r"\b(body|condition|to_apply|calls|branch_computations|called_computations)="
    r"(\{[^}]*\}|%[\w.\-]+)"
)
_TRIP = re.compile(r'"known_trip_count":\{"n":"(\d+)"\}')


def instructions(hlo_text: str) -> dict[str, dict[str, Any]]:
    """Every instruction of a compiled HLO module: its opcode, JAX op name, custom-call target,
    and ``loops``, the trip counts of the ``while`` loops it sits in (outermost first; 0 for a
    loop without a known trip count)."""
    out: dict[str, dict[str, Any]] = {}
    parent: dict[str, tuple[str, int | None]] = {}  # computation -> (caller, trip or None)
    computation = ""
    for line in hlo_text.splitlines():
        if line.endswith("{") and (line.startswith("%") or line.startswith("ENTRY %")):
            computation = line.removeprefix("ENTRY ").split()[0].lstrip("%")
            continue
        m = _INSTRUCTION.match(line)
        if not m:
            continue
        op_name, target, trip = _OP_NAME.search(line), _TARGET.search(line), _TRIP.search(line)
        out[m.group(1)] = {
            "opcode": m.group(2),
            "op_name": op_name.group(1) if op_name else "",
            "target": target.group(1) if target else "",
            "computation": computation,
        }
        for attr, called in _CALLS.findall(line):
            looped = m.group(2) == "while" and attr in ("body", "condition")
            for name in re.findall(r"%([\w.\-]+)", called):
                parent[name] = (
                    computation,
                    (int(trip.group(1)) if trip else 0) if looped else None,
                )
    for info in out.values():
        loops, comp = [], info["computation"]
        for _ in range(len(parent) + 1):  # walk up to the entry computation
            if comp not in parent:
                break
            comp, trip = parent[comp]
            if trip is not None:
                loops.append(trip)
        info["loops"] = loops[::-1]
    return out


def op_seconds(compiled, args: tuple) -> dict[str, tuple[float, int]]:
    """Run ``compiled(*args)`` once under the profiler: seconds and executions per instruction."""
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp, create_perfetto_trace=True)
        try:
            jax.block_until_ready(compiled(*args))
        finally:
            jax.profiler.stop_trace()
        (path,) = glob.glob(os.path.join(tmp, "**", "perfetto_trace.json.gz"), recursive=True)
        with gzip.open(path) as f:
            trace = json.load(f)
    known = instructions(compiled.as_text())
    total: dict[str, list] = collections.defaultdict(lambda: [0.0, 0])
    for event in trace["traceEvents"] if isinstance(trace, dict) else trace:
        name = event.get("name", "")
        if event.get("ph") != "X" or name not in known:
            continue
        if known[name]["opcode"] in CONTROL_FLOW:  # their time is their body's ops
            continue
        total[name][0] += event.get("dur", 0) * 1e-6
        total[name][1] += 1
    return {k: (v[0], v[1]) for k, v in total.items()}


# The compiled kernels' FFI targets: the selection, the planner's search and its preparation.
KNN_TARGETS = ("vgbp_smallest_k", "vgbp_nearest", "vgbp_prepare")
LAPACK_OPS = {"lu", "lu_pivots_to_permutation", "triangular_solve", "cholesky", "qr", "svd", "eigh"}


def kind(info: dict[str, Any]) -> str:
    """What an instruction does, from its opcode, call target and JAX op name (the path of the
    JAX operations it came from: an op inside ``lu`` is LAPACK bookkeeping, whatever it is)."""
    path = info["op_name"].split("/")
    target = info["target"]
    if target == "TopK" or path[-1] == "top_k" or target.startswith(KNN_TARGETS):
        return "k-NN selection"
    if info["target"].startswith("lapack") or LAPACK_OPS.intersection(path):
        return "LAPACK (factorisations, solves)"
    if info["opcode"] == "dot" or path[-1] == "dot_general":
        return "matrix products"
    if path[-1] in ("gather", "scatter", "scatter-add", "dynamic_slice", "dynamic_update_slice"):
        return "memory gather / scatter"
    return "elementwise and reductions"


def by_category(
    compiled, seconds: dict[str, tuple[float, int]], trials: int, steps: int
) -> list[dict[str, Any]]:
    """Seconds per (phase, kind). The phase is ``step`` for an instruction inside a loop of
    ``steps`` iterations within the loop of ``trials`` iterations (the step scan inside the trial
    scan), else ``trial`` (per trial, or once)."""
    known = instructions(compiled.as_text())
    table: dict[tuple[str, str], float] = collections.defaultdict(float)
    for name, (sec, _) in seconds.items():
        loops = known[name]["loops"]
        inner = loops[loops.index(trials) + 1 :] if trials in loops else []
        phase = "step" if steps in inner else "trial"
        table[(phase, kind(known[name]))] += sec
    total = sum(table.values()) or 1.0
    return [
        {"phase": p, "kind": k, "seconds": s, "share": s / total}
        for (p, k), s in sorted(table.items(), key=lambda kv: -kv[1])
    ]


def format_table(rows: list[dict[str, Any]], per: float = 1.0, unit: str = "s") -> str:
    """A Markdown table of ``by_category``; times divided by ``per`` (e.g. the trial count)."""
    lines = [f"| where | what | {unit} | share |", "|---|---|---|---|"]
    for r in rows:
        t = r["seconds"] / per * (1e3 if unit.startswith("ms") else 1.0)
        lines.append(f"| {r['phase']} | {r['kind']} | {t:.2f} | {r['share']:.0%} |")
    return "\n".join(lines)
