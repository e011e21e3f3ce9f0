"""Test-wide JAX settings; they must run before any backend starts.

Two CPU devices so multi-device code paths are exercised everywhere; a persistent compilation cache
in the checkout so reruns skip XLA compilation.
"""

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_num_cpu_devices", 2)
CACHE_DIR = Path(__file__).resolve().parents[1] / ".jax_cache"
jax.config.update("jax_compilation_cache_dir", os.environ.get("VOXELKP_JAX_CACHE", str(CACHE_DIR)))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
