"""Memory as the benchmarks report it: what a compiled program needs, what the device has, and the
peak after running."""

import os
import resource

import jax


def peak_memory() -> tuple[float, str]:
    """(peak bytes, source): the device allocator's peak when it reports one, else host peak RSS."""
    stats = jax.devices()[0].memory_stats() or {}
    if "peak_bytes_in_use" in stats:
        return float(stats["peak_bytes_in_use"]), f"{jax.devices()[0].platform} peak_bytes_in_use"
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0, "host peak RSS (process)"


def compiled_memory(compiled: jax.stages.Compiled) -> dict[str, int]:
    """XLA's buffer assignment of a compiled program: its argument, output and temporary bytes and
    "needed", the bytes live while it runs (arguments + outputs - donated aliases + temporaries;
    on XLA:CPU the temporaries are one allocation, made when the program starts)."""
    stats = compiled.memory_analysis()
    sizes = {name: int(getattr(stats, f"{name}_size_in_bytes"))
             for name in ("argument", "output", "alias", "temp")}
    sizes["needed"] = sizes["argument"] + sizes["output"] - sizes["alias"] + sizes["temp"]
    return sizes


def available_memory() -> tuple[int, str]:
    """(bytes, source): the device allocator's limit when it reports one, else the host memory
    the kernel counts as available now."""
    stats = jax.devices()[0].memory_stats() or {}
    if "bytes_limit" in stats:
        return int(stats["bytes_limit"]), f"{jax.devices()[0].platform} bytes_limit"
    try:
        with open("/proc/meminfo") as meminfo:  # Linux: free memory plus reclaimable caches
            kib = next(int(line.split()[1]) for line in meminfo if line.startswith("MemAvailable"))
        return kib * 1024, "host MemAvailable"
    except (OSError, StopIteration):
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "host free memory"
