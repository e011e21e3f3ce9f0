"""Where a compiled program's time goes, operation by operation: how many XLA operations one call
executes, their own time, and which JAX primitive and which part of the network each comes from.

    profile = operation_profile(compiled, lambda: compiled(*args), calls=5)

The calls run under `jax.profiler.trace`; each operation the profiler records for the program is
looked up in the compiled HLO, whose metadata names the JAX primitive that produced it and its
name scope (`jvp(VoxelKP)/conv3/...` in the forward pass, `transpose(jvp(VoxelKP))/conv3/...` in
the backward). Loops and conditionals are left out of the sums: their time is their bodies',
which are counted operation by operation. The operations' own time is summed over the threads
that ran them, so on a machine with several cores it can exceed the wall time.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import tempfile
import time
from collections.abc import Callable

import jax

_CONTAINERS = ("while", "conditional", "call")
# the first `word(` after the name: the shape before it (a tuple's too) holds no parenthesis
# that follows a letter
_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = .*? ([a-z][\w\-]*)\(")
_OP_NAME = re.compile(r'op_name="([^"]*)"')


def hlo_operations(hlo_text: str) -> dict[str, tuple[str, str]]:
    """Instruction name -> (opcode, JAX op_name metadata, "" where there is none) for every
    instruction of a compiled module's text, nested computations included."""
    operations = {}
    for line in hlo_text.splitlines():
        match = _INSTRUCTION.match(line)
        if match:
            op_name = _OP_NAME.search(line)
            operations[match.group(1)] = (match.group(2), op_name.group(1) if op_name else "")
    return operations


def _primitive(op_name: str) -> str:
    return op_name.rsplit("/", 1)[-1] if op_name else "(no JAX name)"


def _scope(op_name: str, depth: int) -> str:
    """The op_name's first `depth` scopes below the jitted function's own."""
    if not op_name:
        return "(no JAX name)"
    parts = op_name.split("/")[1:]
    return "/".join(parts[:depth]) if len(parts) > 1 else "(top level)"


def _trace_events(folder: str) -> list[dict]:
    paths = glob.glob(os.path.join(folder, "**", "*.trace.json.gz"), recursive=True)
    if not paths:
        raise RuntimeError(f"jax.profiler wrote no trace under {folder}")
    events = []
    for path in paths:
        with gzip.open(path) as file:
            events += json.load(file)["traceEvents"]
    return events


def operation_profile(compiled: jax.stages.Compiled, run: Callable[[], object], calls: int,
                      scope_depth: int = 2, top: int = 15) -> dict:
    """Profiles `calls` calls of `run` (which calls `compiled` once and blocks until it is done).

    Returns:
      dict(calls, wall_s_per_call, executions_per_call, operation_s_per_call, by_primitive,
      by_scope): the two lists hold up to `top` rows, dict(name, executions_per_call,
      operation_s_per_call), the most time first.
    """
    operations = hlo_operations(compiled.as_text())
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        with jax.profiler.trace(folder):
            for _ in range(calls):
                run()
        wall = time.perf_counter() - start
        events = _trace_events(folder)
    executions, seconds = collections.Counter(), collections.Counter()
    for event in events:
        name = event.get("args", {}).get("hlo_op")
        if event.get("ph") != "X" or name not in operations:
            continue
        opcode, op_name = operations[name]
        if opcode in _CONTAINERS:
            continue
        for key in (("primitive", _primitive(op_name)), ("scope", _scope(op_name, scope_depth))):
            executions[key] += 1
            seconds[key] += event["dur"] * 1e-6

    def rows(kind):
        keys = sorted((k for k in seconds if k[0] == kind), key=lambda k: -seconds[k])
        return [dict(name=k[1], executions_per_call=executions[k] / calls,
                     operation_s_per_call=seconds[k] / calls) for k in keys[:top]]

    total = [k for k in executions if k[0] == "primitive"]
    return dict(calls=calls, wall_s_per_call=wall / calls,
                executions_per_call=sum(executions[k] for k in total) / calls,
                operation_s_per_call=sum(seconds[k] for k in total) / calls,
                by_primitive=rows("primitive"), by_scope=rows("scope"))


def profile_table(profile: dict) -> str:
    """Markdown: the totals, then the rows by primitive and by scope."""
    lines = [f"{profile['executions_per_call']:,.0f} operations a call, their own time "
             f"{profile['operation_s_per_call'] * 1e3:.1f} ms summed over threads, "
             f"{profile['wall_s_per_call'] * 1e3:.1f} ms wall (profiler on, "
             f"{profile['calls']} calls)", ""]
    for kind in ("primitive", "scope"):
        lines += [f"| {kind} | operations a call | ms a call |", "|---|---:|---:|"]
        lines += [f"| {row['name']} | {row['executions_per_call']:,.0f} | "
                  f"{row['operation_s_per_call'] * 1e3:.2f} |" for row in profile[f"by_{kind}"]]
        lines.append("")
    return "\n".join(lines)
