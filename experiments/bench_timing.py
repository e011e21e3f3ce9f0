"""Timing of jitted functions for the benchmarks (compile and median run time)."""

from __future__ import annotations

import time

import jax
import numpy as np


def timed(fn, *args, repeats: int) -> tuple[tuple[float, float], float, object]:
    """((compile wall, compile process-CPU seconds), median run seconds, last result) of a jitted
    function. The CPU time is the steadier figure on a machine shared with other jobs."""
    start, start_cpu = time.perf_counter(), time.process_time()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = (time.perf_counter() - start, time.process_time() - start_cpu)
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - start)
    return compile_s, float(np.median(runs)), result
