"""Peak memory as the benchmarks report it."""

import resource

import jax


def peak_memory() -> tuple[float, str]:
    """(peak bytes, source): the device allocator's peak when it reports one, else host peak RSS."""
    stats = jax.devices()[0].memory_stats() or {}
    if "peak_bytes_in_use" in stats:
        return float(stats["peak_bytes_in_use"]), f"{jax.devices()[0].platform} peak_bytes_in_use"
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0, "host peak RSS (process)"
