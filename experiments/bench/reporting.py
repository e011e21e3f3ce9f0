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
    run; result: the last run's output; run_cpu_s: median process CPU seconds of one run."""

    compile_s: float
    compile_cpu_s: float
    run_s: float
    result: object
    run_cpu_s: float


def timed(fn: Callable, *args, repeats: int) -> Timing:
    """Compiles `jax.jit(fn)` for `args`, runs it once untimed (first-run allocations), then
    `repeats` timed runs."""
    if repeats < 1:
        raise ValueError(f"repeats must be at least 1, got {repeats}")
    start, start_cpu = time.perf_counter(), time.process_time()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s, compile_cpu_s = time.perf_counter() - start, time.process_time() - start_cpu
    jax.block_until_ready(compiled(*args))
    runs, cpu_runs = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        result = jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - start)
        cpu_runs.append(time.process_time() - start_cpu)
    return Timing(compile_s, compile_cpu_s, statistics.median(runs), result,
                  statistics.median(cpu_runs))

