"""Timings of jitted functions for the benchmarks (tables: `voxelkp_jax.markdown`)."""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable

import jax


@dataclasses.dataclass(frozen=True)
class Timing:
    """compile_s: wall seconds to lower and compile; compile_cpu_s: process CPU seconds of the same
    (the steadier figure on a machine shared with other jobs); run_s: median wall seconds of one
    run; result: the last run's output."""

    compile_s: float
    compile_cpu_s: float
    run_s: float
    result: object


def timed(fn: Callable, *args, repeats: int) -> Timing:
    """Compiles `jax.jit(fn)` for `args`, runs it once untimed (first-run allocations), then
    `repeats` timed runs."""
    if repeats < 1:
        raise ValueError(f"repeats must be at least 1, got {repeats}")
    start, start_cpu = time.perf_counter(), time.process_time()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s, compile_cpu_s = time.perf_counter() - start, time.process_time() - start_cpu
    jax.block_until_ready(compiled(*args))
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - start)
    return Timing(compile_s, compile_cpu_s, statistics.median(runs), result)
