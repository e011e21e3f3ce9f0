"""The measured dense f32 matmul rate: the yardstick of the benchmarks' useful-work bounds.

A useful-work bound is the time a computation's necessary multiply-adds (active pairs x C_in x C_out
x 2 FLOP for a sparse conv) would take at this rate, so `bound / measured time` says how far an op
is from the limit: 1.0 would be an op that does nothing but dense matmul arithmetic.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp


def matmul_peak_flops(size: int = 2048, repeats: int = 5) -> float:
    """FLOP/s of a jitted f32 [size, size] @ [size, size] product, its fastest of `repeats` runs
    (a peak: on a shared machine the slower runs measure the other jobs)."""
    a = jax.random.normal(jax.random.key(0), (size, size), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (size, size), jnp.float32)
    product = jax.jit(lambda a, b: a @ b).lower(a, b).compile()
    jax.block_until_ready(product(a, b))
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(product(a, b))
        runs.append(time.perf_counter() - start)
    return 2 * size ** 3 / min(runs)
